"""What the linearised loop says about a gain set, and what a run's errors say about it.

Modules (import the one you need; nothing is imported here):
    operating   operating points along a task (the arm on its reference) and the 'model' feed-forward basis
    stability   the one-period map, spectral radius along the task, gain and delay margins (``analyse``)
    response    the loop at the valve inputs: frequency response, sensitivity, disk-margin measures
    margins     gain and phase margins per joint, MIMO disk margin (``loop_margins``, ``task_margins``)
    smooth_margins  differentiable margins for tuning losses
    hunting     valve hunting (limit cycles of play and dead zone) by harmonic balance (``task_hunting``)
    metrics     Table-1 errors of a run, its phases and behaviour (``evaluate``)
"""

__all__ = ["operating", "stability", "response", "margins", "smooth_margins", "hunting", "metrics"]

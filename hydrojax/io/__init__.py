"""The files hydrojax reads and writes for a user.

Modules:
    urdf     a URDF as the rigid-body model (``load_urdf``), with its checks
    runlog   run logs (t, q, u, P_L at the control period): ``read_log``, ``write_log``
    tables   the one CSV reader of paths, joint references and logs (``read_rows``)
"""

__all__ = ["urdf", "runlog", "tables"]

"""Reference engines that hydrojax is checked against (imported lazily; not used by the simulator).

Modules:
    pinocchio     the arm as a Pinocchio model: RNEA, CRBA, ABA and kinematics for the parity tests
    numpy_plant   the closed loop in Python over periods with ``pin.aba`` and numpy hydraulics (the bench's baseline)
"""

__all__ = ["pinocchio", "numpy_plant"]

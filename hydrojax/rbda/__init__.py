"""Rigid-body dynamics algorithms, one per file (Featherstone RBDA): kinematics, RNEA, CRBA, ABA."""

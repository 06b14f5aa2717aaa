"""Vehicle side of the stack: the policies a CAV runs (baselines now, the QMIX agent later)."""

"""Example methods from outside the suite's registry (README, "Your own method"); none is in ``REGISTRY``."""

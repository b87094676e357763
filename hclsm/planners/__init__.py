from hclsm.planners.cem import CEM, PlannerConfig
from hclsm.planners.mppi import MPPI

__all__ = ["CEM", "MPPI", "PlannerConfig"]

"""The planner-only expert: grasps from the objects' poses, OMPL motions, checked execution."""

from coa_hybrid.agents.planner.config import ExpertConfig
from coa_hybrid.agents.planner.execution import PlanStats
from coa_hybrid.agents.planner.expert import PlannerExpert
from coa_hybrid.agents.planner.grasps import GraspPlan, direct_reach

__all__ = ["ExpertConfig", "GraspPlan", "PlanStats", "PlannerExpert", "direct_reach"]

"""The classical stack: collision world, IK, OMPL planning, time parameterization."""

"""Planner errors (children of the project's CoaError)."""

from robots.errors import CoaError, ConfigError  # noqa: F401  (re-exported)


class PlanningError(CoaError):
    """A planning query is malformed (not: a query that has no solution; that is a status)."""

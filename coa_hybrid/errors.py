"""The exception tree. `CoaError` is the root (defined in robots, shared by every package)."""

from planners.errors import PlanningError
from robots.errors import CoaError, InvalidFrame, RobotDescriptionError


class UserInputError(CoaError):
    """Bad input from a user (unknown task, bad flag value, unreadable file): exit code 2.
    The message is one line that names the valid choices."""


class UnknownTaskError(UserInputError):
    def __init__(self, name: str, valid: list[str]):
        super().__init__(f"unknown task {name!r}; valid tasks: {', '.join(valid)}")


class UnsafeCommandError(CoaError):
    """A command that would leave the robot's limits or is not finite; never clamped silently."""


__all__ = [
    "CoaError",
    "InvalidFrame",
    "PlanningError",
    "RobotDescriptionError",
    "UnknownTaskError",
    "UnsafeCommandError",
    "UserInputError",
]

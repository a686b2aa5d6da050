"""The exception tree. `CoaError` is the root (in robots, shared by every package); the command
line turns `UserInputError` and `ConfigError` into exit code 2 and a one-line message."""

from planners.errors import PlanningError
from robots.errors import CoaError, ConfigError, InvalidFrame, RobotDescriptionError

from coa_hybrid.report import FailureCategory


class UserInputError(CoaError):
    """Bad input from a user (unknown task, unreadable file, a run folder already used); the
    message is one line that names what is valid."""


class UnknownTaskError(UserInputError):
    def __init__(self, name: str, valid: list[str]):
        super().__init__(f"unknown task {name!r}; valid tasks: {', '.join(valid)}")


class UnsafeCommandError(CoaError):
    """A command that would leave the robot's limits or is not finite; never clamped silently."""


class TimeUp(CoaError):
    """The episode's time limit came before a control step; the episode ends with `timeout`
    wherever the agent is (checked by the `Actuator`, so it holds in every mode)."""


class EpisodeAborted(CoaError):
    """A check failed inside an agent; the episode ends with verdict `aborted` and this category."""

    def __init__(self, category: FailureCategory):
        super().__init__(category)
        self.category = FailureCategory(category)


__all__ = [
    "CoaError",
    "ConfigError",
    "EpisodeAborted",
    "InvalidFrame",
    "PlanningError",
    "RobotDescriptionError",
    "TimeUp",
    "UnknownTaskError",
    "UnsafeCommandError",
    "UserInputError",
]

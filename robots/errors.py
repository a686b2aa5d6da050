"""The root of the project's exception tree.

`robots` is the package every other package may import, so the root lives here;
`coa_hybrid.errors` re-exports it with the user-facing children.
"""


class CoaError(Exception):
    """Base class of every error this project raises on purpose."""


class ConfigError(CoaError, ValueError):
    """A configuration value outside what is valid; the message names what is."""


class RobotDescriptionError(CoaError):
    """The robot description cannot be found or built."""


class InvalidFrame(CoaError):
    """A frame name that the model does not have; the message lists those it has."""

    def __init__(self, name: str, valid: list[str]):
        super().__init__(f"unknown frame {name!r}; valid frames: {', '.join(valid)}")
        self.name = name
        self.valid = valid

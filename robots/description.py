"""Where the Panda's description lives: the `example-robot-data` wheel.

One URDF feeds both MuJoCo (through MjSpec) and Pinocchio. Nothing is
downloaded: the wheel ships the URDF, SRDF and collision meshes.
"""

from __future__ import annotations

import importlib.metadata
from dataclasses import dataclass
from functools import cached_property
from pathlib import Path

from robots.errors import RobotDescriptionError

TCP_FRAME = "panda_hand_tcp"
HAND_FRAME = "panda_hand"
ARM_LINKS: tuple[str, ...] = tuple(f"panda_link{i}" for i in range(8)) + (
    "panda_hand", "panda_leftfinger", "panda_rightfinger",
)


def _share_dir() -> Path:
    try:
        dist = importlib.metadata.distribution("example-robot-data")
    except importlib.metadata.PackageNotFoundError as exc:  # pragma: no cover - install error
        raise RobotDescriptionError(
            "the 'example-robot-data' wheel is not installed; run `make install`"
        ) from exc
    share = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data")))
    if not (share / "robots" / "panda_description").is_dir():  # pragma: no cover
        raise RobotDescriptionError(f"no panda_description under {share}")
    return share


@dataclass(frozen=True)
class PandaDescription:
    """File locations of the Panda description inside the example-robot-data wheel."""

    @cached_property
    def share_dir(self) -> Path:
        """The `example-robot-data` share folder (a package dir for `package://` URIs)."""
        return _share_dir()

    @property
    def package_dirs(self) -> list[str]:
        return [str(self.share_dir.parent)]

    @property
    def root(self) -> Path:
        return self.share_dir / "robots" / "panda_description"

    @property
    def urdf_path(self) -> Path:
        """Mesh collision model (link STLs, box fingers)."""
        return self.root / "urdf" / "panda.urdf"

    @property
    def capsule_urdf_path(self) -> Path:
        """Capsule (cylinder + sphere) collision model of the same kinematics."""
        return self.root / "urdf" / "panda_collision.urdf"

    @property
    def srdf_path(self) -> Path:
        return self.root / "srdf" / "panda.srdf"

    @property
    def collision_mesh_dir(self) -> Path:
        return self.root / "meshes" / "collision"


PANDA = PandaDescription()

import numpy as np
import pytest

from robots.pinocchio_panda import load_pinocchio_panda


@pytest.fixture(scope="session")
def panda():
    return load_pinocchio_panda()


@pytest.fixture(scope="session")
def mesh_panda():
    """The Panda with its link meshes as collision geometry (MoveIt's model)."""
    return load_pinocchio_panda(geometry="mesh")


@pytest.fixture(scope="session")
def pose_q(panda):
    """pose_q(xyz, q0=HOME_Q): joints that put the TCP at xyz (3,) with the home orientation,
    solved by IK from q0 (the solve must succeed)."""
    from planners.ik import IKProblem, solve_ik
    from robots.limits import HOME_Q

    def solve(xyz, q0=HOME_Q):
        T = panda.fk(HOME_Q).homogeneous.copy()
        T[:3, 3] = xyz
        res = solve_ik(panda, IKProblem(T, q0))
        assert res.ok
        return res.q

    return solve


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    """Two CleanTrash demos with the pot (collected once per test session)."""
    from coa_hybrid.data.collect import CollectConfig, collect

    path = tmp_path_factory.mktemp("data") / "ct.h5"
    r = collect(CollectConfig(task="CleanTrash", out=path, episodes=2, obstacles=True, seed=3, quiet=True))
    assert r["demos"] == 2 and r["complete"]
    return path


@pytest.fixture(scope="session")
def ck(data, tmp_path_factory):
    """A barely trained checkpoint: its actions are noise, which is what the safety layers are for."""
    from coa_hybrid.cli import main

    ck = tmp_path_factory.mktemp("ck") / "ck"
    assert main(["train", "--data", str(data), "--out", str(ck), "--steps", "2", "--batch-size", "2", "--quiet"]) == 0
    return ck


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


# Property tests run the same examples every time (no flaky CI); `HYPOTHESIS_PROFILE=explore`
# searches afresh with more examples.
from hypothesis import settings  # noqa: E402

settings.register_profile("ci", derandomize=True, print_blob=True)
settings.register_profile("explore", max_examples=2000)
import os  # noqa: E402

settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))


def pytest_configure(config):
    """`make mutants`: COA_MUTANT names a safety mechanism to turn off in this run (tests/mutants.py)."""
    if os.environ.get("COA_MUTANT"):
        import coa_hybrid.evaluation.runner  # noqa: F401  (load what the mutant rebinds)
        from tests.mutants import apply

        apply(os.environ["COA_MUTANT"])

import json
from dataclasses import replace

import h5py
import numpy as np
import pytest
import torch

from coa_hybrid.cli import main
from coa_hybrid.data.collect import CollectConfig, collect
from coa_hybrid.data.store import dataset_info, demo_names, open_dataset, open_for_collection, read_stats
from coa_hybrid.agents.planner import ExpertConfig
from coa_hybrid.errors import ConfigError, UserInputError
from coa_hybrid.data.windows import DemoWindows
from coa_hybrid.training.config import SelectOptions, WindowOptions


def _ran_as_trained(run, checkpoint) -> dict:
    """The report of a learned-mode run of `checkpoint`: that checkpoint's weights, a decision
    (with its predicted chain) every 4 actions of 0.1 s from the first step on, until the episode
    ended (out of time, or at a target the environment refused)."""
    import json

    from models.checkpoint import weights_sha256

    rep = json.loads((run / "episode_0000.json").read_text())
    assert rep["run"]["mode"] == "learned" and rep["run"]["checkpoint_sha256"] == weights_sha256(checkpoint)
    decisions = [a for a in rep["affordances"] if "predicted" in a]
    assert decisions and all(isinstance(a["predicted"], str) for a in decisions)
    steps = rep["execution"]["steps"]
    assert len(decisions) == -(-steps // 20) or rep["outcome"]["failure_category"] == "unsafe_command"
    assert rep["outcome"]["failure_category"] in ("timeout", "unsafe_command")
    return rep


def test_layout_of_a_demo(data):
    with open_dataset(data) as f:
        g = f["data"]["demo_0"]
        T = g["actions"].shape[0]
        assert g["obs"]["front_rgb"].shape == (T, 128, 128, 3) and g["obs"]["front_rgb"].dtype == np.uint8
        assert g["obs"]["wrist_depth"].shape == (T, 128, 128) and g["obs"]["wrist_depth"].dtype == np.float32
        assert g["obs"]["proprio"].shape == (T, 16) and g["actions"].shape == (T, 8)
        aff = g["affordance"]
        assert aff["object_bbox"].shape == (T, 4) and aff["movement_points"].shape[0] == T
        assert aff["select_mask"].dtype == bool and aff["text"].shape == (T,)
        assert g.attrs["task"] == "CleanTrash" and g.attrs["seed"] == 3 and g.attrs["success"]
        assert g.attrs["front_K"].shape == (3, 3) and "report" in g.attrs
        # actions are where the commanded joints are one recorded step later
        np.testing.assert_allclose(g["actions"][0, :7], g["obs"]["proprio"][1, :7], atol=0.05)
        assert f["meta"].attrs["schema_version"] == 1 and f["meta"].attrs["next_seed"] == 5
    stats = read_stats(h5py.File(data, "r"))
    assert stats["actions"]["min"].shape == (8,)


def test_info_reports_coverage(data, capsys):
    info = dataset_info(data)
    assert info["demos"] == 2 and info["steps"] > 50 and info["cameras"] == ["front", "wrist"]
    assert info["label_coverage"]["movement"] == 1.0 and 0 < info["label_coverage"]["object"] < 1
    assert info["expert"] == {"clearance": [0.01], "perturbation": [0.0], "travel_height": [0.0], "wrist_margin": [0.0]}
    assert main(["dataset", "info", str(data)]) == 0
    out = capsys.readouterr().out
    assert "2 demos" in out and "expert: clearance 0.01 m, perturbation 0 rad, travel height 0 m, wrist margin 0 rad" in out


@pytest.mark.slow
def test_interrupted_demo_is_dropped_and_collection_resumes(data, tmp_path):
    path = tmp_path / "copy.h5"
    path.write_bytes(data.read_bytes())
    with h5py.File(path, "a") as f:  # what a crash in the middle of a demo leaves behind
        g = f["data"].create_group("incomplete_demo_2")
        g.create_dataset("actions", data=np.zeros((3, 8)))
    r = collect(CollectConfig(task="CleanTrash", out=path, episodes=3, obstacles=True, seed=0, quiet=True))
    assert r["resumed_from"] == 2 and r["demos"] == 3 and r["new_demos"] == 1
    with open_dataset(path) as f:
        assert demo_names(f) == ["demo_0", "demo_1", "demo_2"]
        assert f["data"]["demo_2"].attrs["seed"] == 5  # continues the seed sequence, not --seed
        assert not [n for n in f["data"] if n.startswith("incomplete")]


def test_a_file_of_another_task_is_refused(data):
    with pytest.raises(UserInputError, match="choose another --out"):
        open_for_collection(data, task="CleanTrash", obstacles=False, fingerprint={}, command="")


def test_bad_files_are_one_line_errors(tmp_path, capsys):
    junk = tmp_path / "junk.h5"
    junk.write_text("not hdf5")
    assert main(["dataset", "info", str(junk)]) == 2
    assert "not an HDF5 dataset" in capsys.readouterr().err


def test_windows_for_training(data):
    ds = DemoWindows(data, n_obs=2, horizon=8)
    item = ds[0]
    assert item["rgb"].shape == (2, 2, 3, 128, 128) and item["rgb"].dtype == torch.float32
    assert 0.0 <= float(item["rgb"].min()) and float(item["rgb"].max()) <= 1.0
    assert torch.equal(item["rgb"][0], item["rgb"][1])  # history before the start repeats frame 0
    assert item["proprio"].shape == (2, 16) and item["actions"].shape == (8, 8)
    assert item["overlay"].shape == (3, 128, 128) and item["select_mask"].shape == (4,)
    assert isinstance(item["text"], str) and item["text"].startswith("object:")
    acts = torch.stack([ds[i]["actions"] for i in range(0, len(ds), 5)])
    assert float(acts.min()) >= -1.0 - 1e-5 and float(acts.max()) <= 1.0 + 1e-5
    # the overlay is the frame with the chain drawn on it
    raw = item["rgb"][-1, 0]
    assert float((item["overlay"] - raw).abs().sum()) > 1.0
    # actions are relative to the joints at t, and come back exactly
    g = h5py.File(data, "r")["data"]["demo_0"]
    a, q = g["actions"][:8], g["obs"]["proprio"][0, :7]
    np.testing.assert_allclose(ds.normalizer.to_absolute(item["actions"].numpy(), q), a, atol=1e-5)
    np.testing.assert_allclose(ds.normalizer.unnormalize_actions(ds.normalizer.normalize_actions(a)), a, atol=1e-5)
    last = ds[ds.lengths[(0, "demo_0")] - 1]["actions"]
    assert torch.equal(last[0], last[-1])  # the chunk after the end repeats the last action
    with pytest.raises(UserInputError, match="cameras"):
        DemoWindows(data, cameras=("side",))


def test_windows_pool_several_files(data, tmp_path):
    other = tmp_path / "other.h5"
    other.write_bytes(data.read_bytes())
    one, both = DemoWindows(data), DemoWindows([data, other])
    assert both.demos_per_file == [2, 2] and len(both) == 2 * len(one)
    assert torch.equal(both[len(one)]["actions"], one[0]["actions"])  # file 1 follows file 0
    only_second = DemoWindows([data, other], demos=[2])
    assert list(only_second.lengths) == [(1, "demo_0")]
    with pytest.raises(UserInputError, match="out of range"):
        DemoWindows([data, other], demos=[4])


def test_show_writes_overlay_pngs(data, tmp_path):
    out = tmp_path / "show"
    assert main(["show", "--data", str(data), "--demo", "1", "--out", str(out), "--every", "20", "--video"]) == 0
    pngs = sorted(out.glob("step_*.png"))
    assert len(pngs) >= 3 and (out / "overlay.mp4").stat().st_size > 1000
    assert main(["show", "--data", str(data), "--demo", "9", "--out", str(out)]) == 2
    live = tmp_path / "live"
    assert main(["show", "--task", "CleanTrash", "--seed", "2", "--out", str(live), "--every", "40"]) == 0
    assert len(list(live.glob("step_*.png"))) >= 2


def test_collect_command_and_its_errors(tmp_path, capsys):
    out = tmp_path / "one.h5"
    assert main(["collect", "--task", "CleanTrash", "--episodes", "1", "--seed", "8", "--out", str(out), "--quiet"]) == 0
    assert "1 demos (1 new" in capsys.readouterr().out
    assert main(["collect", "--task", "CleanTrash", "--episodes", "1", "--out", str(out), "--quiet"]) == 0
    assert "1 demos (0 new" in capsys.readouterr().out  # already complete: nothing to do
    assert main(["collect", "--task", "CleanTrash", "--obstacles", "--episodes", "1", "--out", str(out)]) == 2
    assert "choose another --out" in capsys.readouterr().err
    assert main(["collect", "--task", "CleanTrash", "--episodes", "0", "--out", str(out)]) == 2


def test_training_is_seeded_and_resumes_exactly(data, tmp_path):
    from coa_hybrid.training.stages import TrainConfig, train
    from models.checkpoint import load_checkpoint

    # with dropout: its masks are drawn per step, so a resumed run draws the same ones
    kw = dict(data=data, batch_size=4, val_every=3, seed=1, quiet=True, val_fraction=0.5, dropout=0.1)
    straight = train(TrainConfig(out=tmp_path / "a", steps=6, **kw))
    assert straight["val_total"] is not None and straight["train_demos"] == 1 and straight["val_demos"] == 1
    train(TrainConfig(out=tmp_path / "b", steps=3, **kw))
    train(TrainConfig(out=tmp_path / "b", steps=6, resume=True, **kw))
    pa, sa, _ = load_checkpoint(tmp_path / "a")
    pb, sb, _ = load_checkpoint(tmp_path / "b")
    assert pa.cfg.dropout == 0.1
    for (k, va), (_, vb) in zip(pa.state_dict().items(), pb.state_dict().items()):
        assert torch.equal(va, vb), k
    assert [e["step"] for e in sb["log"]] == [3, 6] and sa["log"][-1]["val_total"] == sb["log"][-1]["val_total"]
    with pytest.raises(UserInputError, match="--resume"):
        train(TrainConfig(out=tmp_path / "a", steps=6, **kw))
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "c"), "--variant", "dp", "--steps", "2",
                 "--batch-size", "2", "--quiet"]) == 0
    assert load_checkpoint(tmp_path / "c")[0].cfg.variant == "dp"
    assert main(["train", "--data", str(data), "--out", str(tmp_path / "d"), "--variant", "gpt"]) == 2


def test_learned_mode_runs_a_checkpoint_in_closed_loop_and_reports_it(ck, tmp_path):
    import json

    out = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(ck),
                 "--seed", "4", "--time-limit", "2.0", "--out", str(out), "--quiet", "--video"]) == 0
    rep = json.loads((out / "episode_0000.json").read_text())
    assert rep["run"]["mode"] == "learned" and len(rep["run"]["checkpoint_sha256"]) == 64
    # the predicted chain of every decision is in the report
    assert rep["affordances"] and all("predicted" in a for a in rep["affordances"])
    # a barely trained policy, used as predicted, asks for a target past a joint stop: the
    # environment refuses it (nothing past the stop is sent) and the report says which and where
    assert rep["outcome"]["failure_category"] == "unsafe_command" and rep["outcome"]["verdict"] == "aborted"
    refused = rep["affordances"][-1]["rejected_command"]
    assert "outside" in refused and "panda_joint" in refused
    assert next(c for c in rep["checks"] if c["id"] == "exec_commands")["code"] != "E_LIMIT_Q"
    ids = {c["id"] for c in rep["checks"]}
    assert {"exec_commands", "exec_contacts", "task_success"} <= ids
    # the video shows the policy's camera at the policy image's aspect, so its chain lands right
    import imageio.v2 as imageio
    frame = imageio.get_reader(str(out / "episode_0000.mp4")).get_data(0)
    assert frame.shape == (512, 512, 3)
    assert main(["run", "--task", "CleanTrash", "--mode", "learned", "--checkpoint", str(tmp_path / "none"),
                 "--out", str(tmp_path / "r2")]) == 2
    assert rep["run"]["decoding"] == {"execute": 4, "samples": 1, "source": "default"}


def test_decoding_options_decide_more_often_from_several_samples(ck, tmp_path, capsys):
    import json

    out = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(ck),
                 "--seed", "4", "--time-limit", "1.0", "--out", str(out), "--quiet", "--execute", "2",
                 "--samples", "3"]) == 0
    rep = json.loads((out / "episode_0000.json").read_text())
    assert rep["run"]["decoding"] == {"execute": 2, "samples": 3, "source": "command line"}
    assert rep["outcome"]["failure_category"] == "unsafe_command"  # as above: a target past a stop, refused
    assert "outside" in rep["affordances"][-1]["rejected_command"]
    # the same seed and options give the same report
    again = tmp_path / "again"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(ck),
                 "--seed", "4", "--time-limit", "1.0", "--out", str(again), "--quiet", "--execute", "2",
                 "--samples", "3"]) == 0
    rep2 = json.loads((again / "episode_0000.json").read_text())
    assert rep2["affordances"] == rep["affordances"] and rep2["execution"] == rep["execution"]
    capsys.readouterr()
    assert main(["run", "--task", "CleanTrash", "--mode", "learned", "--checkpoint", str(ck), "--execute", "9",
                 "--out", str(tmp_path / "r3"), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "valid: 1..8" in err[0]
    assert main(["run", "--task", "CleanTrash", "--samples", "0"]) == 2


def test_a_checkpoint_keeps_the_decoding_it_runs_with_and_the_command_line_overrides_it(ck, tmp_path, capsys):
    import json
    import shutil

    from coa_hybrid.policy.decoding import DECODING_FILE, Decoding, load_decoding

    kept = tmp_path / "kept"
    shutil.copytree(ck, kept)
    assert main(["checkpoint", str(kept)]) == 0
    out = capsys.readouterr().out
    assert "decoding: execute 4, samples 1, in range off, track off, DDIM steps " in out and "(the default)" in out
    assert main(["checkpoint", str(kept), "--execute", "2", "--samples", "3", "--in-range"]) == 0
    out = capsys.readouterr().out
    assert "decoding: execute 2, samples 3, in range on, track off, DDIM steps" in out and "(kept in the checkpoint)" in out
    assert json.loads((kept / DECODING_FILE).read_text()) == {"execute": 2, "samples": 3, "in_range": True}
    run = ["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(kept), "--seed", "4",
           "--time-limit", "1.0", "--quiet"]

    def decoding(out, *flags):
        assert main(run + ["--out", str(tmp_path / out), *flags]) == 0
        rep = json.loads((tmp_path / out / "episode_0000.json").read_text())
        return rep["run"]["decoding"], rep

    d, rep = decoding("a")
    assert d == {"execute": 2, "samples": 3, "in_range": True, "source": "checkpoint"}
    assert rep["outcome"]["failure_category"] == "unsafe_command"  # in range asked for, none drawn was
    assert rep["execution"]["out_of_range_chunks"] > 0
    # naming any decoding flag sets the whole decoding: the unnamed ones at their defaults
    d, rep = decoding("b", "--samples", "2")
    assert d == {"execute": 4, "samples": 2, "source": "command line"} and "out_of_range_chunks" not in rep["execution"]
    d, rep = decoding("s", "--samples", "2", "--ddim-steps", "2")  # fewer DDIM steps a chunk: reported
    assert d == {"execute": 4, "samples": 2, "ddim_steps": 2, "source": "command line"}
    # ablate runs each checkpoint with its own decoding too
    assert main(["ablate", "--task", "CleanTrash", "--obstacles", "--episodes", "1", "--seed", "4", "--modes", "learned",
                 "--checkpoint", str(kept), "--time-limit", "1.0", "--out", str(tmp_path / "ab"), "--quiet"]) == 0
    rep = json.loads(next((tmp_path / "ab").glob("learned*/episode_0000.json")).read_text())
    assert rep["run"]["decoding"]["source"] == "checkpoint" and rep["run"]["decoding"]["samples"] == 3
    # the default decoding removes the file; so does --default-decoding
    assert main(["checkpoint", str(kept), "--samples", "1"]) == 0 and not (kept / DECODING_FILE).exists()
    assert main(["checkpoint", str(kept), "--samples", "2"]) == 0 and (kept / DECODING_FILE).exists()
    assert main(["checkpoint", str(kept), "--default-decoding"]) == 0 and not (kept / DECODING_FILE).exists()
    capsys.readouterr()
    # bad input: one line each, and nothing written
    for bad, says in ((["--samples", "1", "--in-range"], "--in-range chooses among the chunks drawn"),
                      (["--samples", "2", "--default-decoding"], "--default-decoding forgets the kept decoding"),
                      (["--ddim-steps", "100000"], "is more than the policy's")):
        assert main(["checkpoint", str(kept), *bad]) == 2 and not (kept / DECODING_FILE).exists()
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and says in err[0]
    assert main(["checkpoint", str(tmp_path / "none")]) == 2
    assert "no checkpoint folder" in capsys.readouterr().err
    (kept / DECODING_FILE).write_text('{"samples": "many"}')
    assert main(run + ["--out", str(tmp_path / "c")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "must be a JSON object of execute (int >= 1), samples (int >= 1), in_range" in err[0]
    assert main(["checkpoint", str(kept)]) == 2  # described only once its file is mended
    assert main(["checkpoint", str(kept), "--samples", "4"]) == 0  # which naming a decoding does
    assert load_decoding(kept) == Decoding(samples=4)
    (tmp_path / "empty").mkdir()
    assert main(["checkpoint", str(tmp_path / "empty"), "--samples", "4"]) == 2  # not a checkpoint: nothing written
    assert not (tmp_path / "empty" / DECODING_FILE).exists()


def test_in_range_decoding_counts_the_chunks_it_never_sends(ck, tmp_path, monkeypatch):
    import json
    from types import SimpleNamespace

    import coa_hybrid.agents.learned as agent
    from robots.limits import HOME_Q

    args = ["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(ck), "--seed", "4",
            "--time-limit", "1.0", "--quiet", "--samples", "3", "--in-range"]
    assert main(args + ["--out", str(tmp_path / "a")]) == 0
    rep = json.loads((tmp_path / "a" / "episode_0000.json").read_text())
    assert rep["run"]["decoding"] == {"execute": 4, "samples": 3, "in_range": True, "source": "command line"}
    n_in_range = 3 * len(rep["affordances"]) - rep["execution"]["out_of_range_chunks"]
    assert n_in_range > 0  # (the test checkpoint is barely trained: some of its samples leave the range)
    # a range no chunk keeps (1 mrad about home): every sample drawn is counted, and with none
    # in range the choice falls back to all of them (the command is then sent and checked as usual)
    monkeypatch.setattr(agent, "FRANKA_LIMITS", SimpleNamespace(q_min=HOME_Q - 1e-3, q_max=HOME_Q + 1e-3))
    assert main(args + ["--out", str(tmp_path / "b")]) == 0
    rep = json.loads((tmp_path / "b" / "episode_0000.json").read_text())
    assert rep["execution"]["out_of_range_chunks"] == 3 * len(rep["affordances"]) > 0


def test_tracking_locates_the_object_and_grasp_near_where_the_last_decision_put_them(ck, tmp_path, monkeypatch,
                                                                                     capsys):
    import dataclasses
    import json

    import numpy as np
    import torch

    import coa_hybrid.agents.learned as agent
    from coa_hybrid.policy.loading import load_policy
    from coa_hybrid.policy.decoding import Decoding
    from coa_hybrid.sim.cell import Cell
    from coa_hybrid.sim.env import EnvConfig, Environment
    from coa_hybrid.report import SafetyReport
    from coa_hybrid.tasks import make_task
    from models.policy import CoAPolicy

    # the barely trained test policy rarely selects the object: make it select everything but at
    # every third decision (which drops the object, as once it is held), so both paths are taken
    predict_chain, calls = CoAPolicy.predict_chain, [0]

    def selecting(self, context, track=None):
        chain = predict_chain(self, context, track)
        calls[0] += 1
        select = torch.ones_like(chain.select)
        select[:, 0] = calls[0] % 3 != 0
        return dataclasses.replace(chain, select=select)

    monkeypatch.setattr(CoAPolicy, "predict_chain", selecting)
    env = Environment(make_task("CleanTrash", obstacles=True), EnvConfig())
    env.reset(4)
    lp = load_policy(ck)
    bot = agent.PolicyAgent(Cell(env, env.success), SafetyReport(run={}), lp, decoding=Decoding(track=1),
                            instruction=env.instruction, label="trash", time_limit=90.0)
    g, window, wh = lp.policy.locator.grid, lp.policy.cfg.locator_window, np.array(lp.image_wh, float)
    cells = lambda p: np.floor(np.clip(p, 0, 1 - 1e-6) * g)  # noqa: E731
    tracked = released = 0
    for i in range(9):
        before = bot._tracked
        acts, chain, _ = bot.decide()
        env.step(np.concatenate([acts[0][:7], [acts[0][7]]]))
        # a decision that selected the object and grasp passes them on; one that did not, nothing
        assert (bot._tracked is not None) == (chain.select_mask[0] and chain.select_mask[1])
        if before is None:
            released += i > 0
            continue
        tracked += 1
        points = np.array([0.5 * (np.array(chain.object.box[:2]) + chain.object.box[2:])] if chain.object else [])
        ref = before[0].numpy() if chain.object else before[0, 1:].numpy()
        points = np.concatenate([points.reshape(-1, 2), np.asarray(chain.grasp.uv)]) / wh
        assert np.all(np.abs(cells(points) - cells(ref[:len(points)])) <= 1 + window)
    assert tracked >= 4 and released >= 2
    # in a run, the report names it; a policy without dynamic selection never lets go of its
    # target: refused, in one line
    run = ["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(ck), "--seed", "4",
           "--time-limit", "1.0", "--quiet"]
    assert main(run + ["--track", "1", "--out", str(tmp_path / "a")]) == 0
    rep = json.loads((tmp_path / "a" / "episode_0000.json").read_text())
    assert rep["run"]["decoding"] == {"execute": 4, "samples": 1, "track": 1, "source": "command line"}
    lp.policy.cfg = dataclasses.replace(lp.policy.cfg, dynamic_selection=False)
    import coa_hybrid.evaluation.runner as runner
    monkeypatch.setattr(runner, "load_policy", lambda path: lp)
    capsys.readouterr()
    assert main(run + ["--track", "2", "--out", str(tmp_path / "b")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--track follows the object while the chain selects it" in err[0]
    assert main(run + ["--track", "-1", "--out", str(tmp_path / "c")]) == 2


@pytest.mark.slow
def test_verified_mode_checks_every_chunk_and_falls_back_to_the_planner(ck, tmp_path):
    import json

    import imageio.v2 as imageio

    out = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "verified", "--world", "oracle",
                 "--checkpoint", str(ck), "--seed", "4", "--out", str(out), "--quiet", "--video"]) == 0
    rep = json.loads((out / "episode_0000.json").read_text())
    assert rep["run"]["mode"] == "verified" and rep["run"]["world"] == "oracle"
    decisions = [a for a in rep["affordances"] if "filter" in a]
    assert decisions and all(set(a["verdicts"]) >= {"object", "grasp", "spatial", "movement"} for a in decisions)
    assert all(a["filter"]["code"] in ("OK", "R_ACTION_SMOOTHED") or a["filter"]["code"].startswith("E_ACTION")
               for a in decisions)
    # the noise policy stalls or is rejected; every segment it cannot do falls back to the planner
    fallbacks = [a for a in rep["affordances"] if "fallback" in a]
    assert fallbacks and rep["execution"]["interventions"]["fallback_segments"] == len(fallbacks)
    iv = rep["execution"]["interventions"]
    assert rep["outcome"]["intervened"] == sum(iv.get(k, 0) for k in ("smoothed_chunks", "rejected_chunks",
                                                                        "fallback_segments"))
    checks = {c["id"]: c for c in rep["checks"]}
    assert checks["exec_commands"]["status"] == "pass" and checks["exec_contacts"]["status"] == "pass"
    assert checks["runtime_filter"]["status"] == "pass" and "verify[movement]" in checks
    assert rep["outcome"]["success"] and not rep["outcome"]["violations"]
    # learned and verified chains side by side
    assert imageio.get_reader(str(out / "episode_0000.mp4")).get_data(0).shape == (512, 1024, 3)
    # in the perceived world nothing of the noise policy's chain verifies: the planner has nothing to
    # execute, the policy is asked again, and the episode fails honestly, without touching anything
    out = tmp_path / "perceived"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "verified", "--checkpoint", str(ck),
                 "--seed", "4", "--out", str(out), "--quiet"]) == 0
    rep = json.loads((out / "episode_0000.json").read_text())
    assert rep["run"]["world"] == "perceived" and rep["outcome"]["failure_category"] == "no_verified_chain"
    assert not rep["outcome"]["collision"] and not rep["outcome"]["violations"] and not rep["outcome"]["disturbed"]
    assert rep["execution"]["interventions"]["fallback_without_chain"] == 21
    assert [s["finished_by"] for s in rep["execution"]["segments"]] == ["none"]


def test_perturbed_demonstrations_record_the_clean_plan(data, tmp_path):
    """DART: the expert sends its plan plus a smooth offset; the recorded action is the plan, so
    each label points back from where the arm was pushed to. The clean file's labels are where
    the arm is one step later (to tracking lag)."""
    path = tmp_path / "dart.h5"
    r = collect(CollectConfig(task="CleanTrash", out=path, episodes=1, obstacles=True, seed=3, quiet=True,
                              expert=ExpertConfig(perturbation=0.03)))
    assert r["demos"] == 1

    def label_minus_next_q(file):
        with open_dataset(file) as f:
            g = f["data"]["demo_0"]
            return np.abs(g["actions"][:-1, :7] - g["obs"]["proprio"][1:, :7]).max(1), g.attrs["perturbation"]

    clean, p0 = label_minus_next_q(data)
    pushed, p1 = label_minus_next_q(path)
    assert p0 == 0.0 and p1 == 0.03
    assert clean.max() < 0.005
    assert np.median(pushed) > 0.005 and pushed.max() > 0.03  # the arm was off its plan, by centimetres
    with pytest.raises(ConfigError, match="--perturb must be in"):
        CollectConfig(task="CleanTrash", out=path, episodes=1, expert=ExpertConfig(perturbation=0.5))


def test_perturbation_offsets_vanish_at_segment_ends():
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.agents.planner.expert import ExpertConfig, PlannerExpert
    from coa_hybrid.report import SafetyReport
    from coa_hybrid.tasks import make_task

    env = Environment(make_task("CleanTrash"))
    env.reset(0)
    off = PlannerExpert(env, SafetyReport(run={})).executor._perturbation(50)
    assert not off.any()
    on = PlannerExpert(env, SafetyReport(run={}), ExpertConfig(perturbation=0.03)).executor._perturbation(50)
    assert np.abs(on[-1]).max() < 1e-12 and np.abs(on[0]).max() < 0.03 * 0.01 * 5
    mid = np.abs(on[24]).max()
    assert 0.005 < mid < 0.15 and np.all(np.abs(np.diff(on, axis=0)) < 0.01)  # smooth: < 0.5 rad/s at 50 Hz
    env.close()


def test_wider_clearance_demonstrations_keep_it_in_every_transit(tmp_path):
    """collect --clearance: the expert keeps the wider margin from every obstacle in transit
    (checked on its dense collision checks), and the file records it per demo."""
    path = tmp_path / "wide.h5"
    r = collect(CollectConfig(task="CleanTrash", out=path, episodes=1, obstacles=True, seed=3, quiet=True,
                              expert=ExpertConfig(clearance=0.04)))
    assert r["demos"] == 1
    with open_dataset(path) as f:
        g = f["data"]["demo_0"]
        assert g.attrs["clearance"] == 0.04
        report = json.loads(g.attrs["report"])
    transit = [c for c in report["checks"] if c["id"].startswith(("collision[transit", "collision[transfer",
                                                                    "collision[return_home"))]
    assert transit and all(c["status"] == "pass" and c["threshold"] == 0.04 for c in transit)
    assert min(c["value"] for c in transit) >= 0.04
    with pytest.raises(ConfigError, match="--clearance must be in"):
        CollectConfig(task="CleanTrash", out=path, episodes=1, expert=ExpertConfig(clearance=0.2))


def test_over_the_top_demonstrations_carry_high_past_the_pot(tmp_path):
    """collect --travel-height: the expert lifts each wad straight up to the height, carries it
    across there and opens over the bin at that height; the empty hand goes across at it and
    straight down onto the next pre-grasp. So the hand passes the pot high above its foliage;
    the route is reported, and the file records the height per demo."""
    from coa_hybrid.tasks.clean_trash import FOLIAGE_RADIUS, FOLIAGE_Z

    path = tmp_path / "high.h5"
    r = collect(CollectConfig(task="CleanTrash", out=path, episodes=1, obstacles=True, seed=3, quiet=True,
                              expert=ExpertConfig(clearance=0.04, travel_height=0.36)))
    assert r["demos"] == 1
    with open_dataset(path) as f:
        g = f["data"]["demo_0"]
        assert g.attrs["travel_height"] == 0.36
        report = json.loads(g.attrs["report"])
        proprio = g["obs"]["proprio"][:]
    checks = {c["id"]: c for c in report["checks"]}
    transfers = [k for k in checks if k.startswith("travel[transfer[")]
    assert transfers and all(checks[k]["status"] == "pass" for k in transfers)
    for k in transfers:
        name = k[len("travel["):-1]
        assert checks[k]["message"].endswith("up, across") and f"collision[rise[{name}]]" in checks
        release = checks[f"ik[release[{name[len('transfer['):-1]}]]"]
        assert release["status"] == "pass" and ", 0.36]" in release["message"]  # opens at the height
    assert report["outcome"]["success"]  # each wad dropped from there lands in the bin
    # the recorded carries: joint positions while held, by forward kinematics
    from robots.pinocchio_panda import load_pinocchio_panda
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task
    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(3)
    pot = env.object_position("flower_pot")
    env.close()
    panda = load_pinocchio_panda()
    tcp = np.array([panda.fk(q[:7]).translation for q in proprio])
    near = np.linalg.norm(tcp[:, :2] - pot[:2], axis=1) < FOLIAGE_RADIUS + 0.06
    assert near.any() and tcp[near, 2].min() > FOLIAGE_Z + FOLIAGE_RADIUS + 0.04
    with pytest.raises(ConfigError, match="--travel-height must be 0 .off. or in"):
        CollectConfig(task="CleanTrash", out=path, episodes=1, expert=ExpertConfig(travel_height=0.1))
    with pytest.raises(ConfigError, match=r"--wrist-margin must be in \[0, 1\) rad"):
        CollectConfig(task="CleanTrash", out=path, episodes=1, expert=ExpertConfig(wrist_margin=1.5))
    with pytest.raises(ConfigError, match="wrist_margin must be a finite value >= 0"):
        ExpertConfig(wrist_margin=-0.1)


def test_head_samples_lift_the_chain_onto_the_objects(data):
    """The head stage's view: every step in memory, the robot's state by forward kinematics and
    the chain's grasp point lifted by the depth image onto the trash it points at."""
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task
    from coa_hybrid.data.windows import HeadSamples
    from coa_hybrid.policy.features import LIFT_SCALE
    from robots.pinocchio_panda import load_pinocchio_panda

    base = DemoWindows(data).normalizer
    hs = HeadSamples(data, base, overlay_size=32, quiet=True)
    with open_dataset(data) as f:
        proprio = np.concatenate([f["data"][n]["obs"]["proprio"][()] for n in demo_names(f)])
        seed0 = int(f["data"]["demo_0"].attrs["seed"])
    a = hs.arrays
    assert len(hs) == len(proprio) and a["overlay"].shape == (len(proprio), 3, 32, 32) and a["overlay"].dtype == np.uint8
    np.testing.assert_array_equal(hs.normalizer.proprio_mean, base.proprio_mean)  # the backbone's statistics
    np.testing.assert_allclose(a["head_state"][:, :9], base.normalize_proprio(proprio)[:, :9], atol=1e-5)
    tcp = load_pinocchio_panda().fk(proprio[10, :7].astype(float)).translation
    np.testing.assert_allclose(a["head_state"][10, 9:12], tcp, atol=1e-5)
    assert list(np.unique(hs.demo_index)) == [0, 1]
    # the first step's grasp point, lifted, lies on one of the demo's trash objects
    assert a["select_mask"][0, 1]
    grasp = a["head_state"][0, 18:21] / LIFT_SCALE + a["head_state"][0, 9:12]
    task = make_task("CleanTrash", obstacles=True)
    env = Environment(task)
    env.reset(seed0)
    nearest = min(np.linalg.norm(env.object_position(w) - grasp) for w in task.manipulands(env.layout))
    assert nearest < 0.03
    # no placement selected: its features are zero
    off = ~a["select_mask"][:, 2]
    assert off.any() and np.all(a["head_state"][off, 21:24] == 0)
    # a fine-tune keeps the action scale its head was trained on, whatever range the new data span
    span = hs.normalizer.action_max - hs.normalizer.action_min  # a range twice as wide, same centre
    wide = replace(hs.normalizer, action_min=hs.normalizer.action_min - span / 2,
                   action_max=hs.normalizer.action_max + span / 2)
    kept = HeadSamples(data, wide, keep_action_range=True, quiet=True)
    np.testing.assert_array_equal(kept.normalizer.action_min, wide.action_min)
    np.testing.assert_allclose(kept.arrays["actions"], 0.5 * a["actions"], atol=1e-5)
    assert np.array_equal(HeadSamples(data, wide, quiet=True).normalizer.action_max, hs.normalizer.action_max)


@pytest.mark.slow
def test_head_samples_can_condition_on_the_chain_the_policy_predicts(data, ck, tmp_path, capsys):
    """--predicted-chain: at a share of the steps the head reads the chain the init's backbone and
    chain head predict from that step's observation history (as in closed loop), not the label;
    the other steps and every action label stay as they were."""
    from coa_hybrid.data.windows import HeadSamples, Normalizer
    from models.checkpoint import load_checkpoint
    from models.tokenizer import Tokenizer

    policy, state, _ = load_checkpoint(ck)
    policy.eval()
    norm = Normalizer.from_json(state["normalizer"])
    gt = HeadSamples(data, norm, overlay_size=32, quiet=True)
    kw = dict(overlay_size=32, quiet=True, chain_policy=policy, cameras=tuple(state["cameras"]))
    pr = HeadSamples(data, norm, predicted_fraction=0.5, **kw)
    m = pr.predicted
    assert not gt.predicted.any() and 0.3 < m.mean() < 0.7
    for k, v in gt.arrays.items():
        assert np.array_equal(v[~m], pr.arrays[k][~m]), k  # the labelled steps are untouched
    assert np.array_equal(gt.arrays["actions"], pr.arrays["actions"])  # the expert's labels everywhere
    assert not np.allclose(gt.arrays["grasp"][m], pr.arrays["grasp"][m])
    # the predicted steps hold what the backbone predicts from the same window a training batch gives it
    windows = DemoWindows(data, normalizer=norm, cameras=tuple(state["cameras"]), overlay=False)
    words, pad = Tokenizer(policy.cfg.vocab, policy.cfg.max_text_len).encode([windows[0]["instruction"]])
    idx = np.flatnonzero(m)[[0, 1, -1]]
    items = [windows[int(i)] for i in idx]
    with torch.no_grad():
        chain = policy.predict_chain(policy.encode(torch.stack([it["rgb"] for it in items]),
                                                   torch.stack([it["proprio"] for it in items]),
                                                   words.expand(3, -1), pad.expand(3, -1)))
    for key, value in (("select_mask", chain.select), ("box", chain.box), ("grasp", chain.grasp),
                       ("movement", chain.movement)):
        np.testing.assert_allclose(pr.arrays[key][idx], value.numpy(), atol=1e-5, err_msg=key)
    # seeded: the same steps again; all of them at 1
    assert np.array_equal(HeadSamples(data, norm, predicted_fraction=0.5, **kw).predicted, m)
    assert HeadSamples(data, norm, predicted_fraction=1.0, **kw).predicted.all()
    with pytest.raises(ConfigError, match=r"--predicted-chain must be in \[0, 1\]"):
        HeadSamples(data, norm, predicted_fraction=1.5, **kw)
    # the head stage takes it and records how many steps read a predicted chain
    out = tmp_path / "pred"
    assert main(["train", "--stage", "head", "--init-from", str(ck), "--data", str(data), "--out", str(out),
                 "--predicted-chain", "0.5", "--steps", "2", "--batch-size", "4", "--quiet"]) == 0
    assert load_checkpoint(out)[1]["predicted_chain_steps"] == int(m.sum())
    capsys.readouterr()
    assert main(["train", "--predicted-chain", "0.5", "--data", str(data), "--out", str(tmp_path / "c"),
                 "--quiet"]) == 2
    assert "--predicted-chain is for --stage head" in capsys.readouterr().err


def test_head_stage_keeps_the_backbone_and_trains_a_head_on_the_chain(data, ck, tmp_path, capsys):
    from coa_hybrid.training.stages import TrainConfig, train
    from models.checkpoint import load_checkpoint, weights_sha256

    out = tmp_path / "head"
    assert main(["train", "--stage", "head", "--init-from", str(ck), "--data", str(data), "--out", str(out),
                 "--steps", "4", "--batch-size", "8", "--val-every", "2", "--quiet"]) == 0
    policy, state, _ = load_checkpoint(out)
    base, base_state, _ = load_checkpoint(ck)
    assert policy.cfg.head_condition == "chain" and state["stage"] == "head" and state["init_from"] == str(ck)
    assert state["init_sha256"] == weights_sha256(ck)
    trained = policy.state_dict()
    for k, v in base.state_dict().items():
        if policy.is_head_parameter(k):
            continue
        assert torch.equal(v, trained[k]), k  # the backbone and chain head are kept as they were
    assert state["normalizer"]["proprio_mean"] == base_state["normalizer"]["proprio_mean"]
    # resumable like the full stage: 2 + 2 steps give the same weights as 4
    kw = dict(data=data, batch_size=8, val_every=2, quiet=True, stage="head")
    train(TrainConfig(out=tmp_path / "b", steps=2, init_from=ck, **kw))
    train(TrainConfig(out=tmp_path / "b", steps=4, resume=True, **kw))
    for k, v in load_checkpoint(tmp_path / "b")[0].state_dict().items():
        assert torch.equal(v, trained[k]), k
    # from a head-stage checkpoint of the same variant the head is fine-tuned (a DAgger round), not new:
    # whatever the seed, it starts from that head; another seed gives a fresh head another init
    head = [k for k in trained if policy.is_head_parameter(k)]

    def head_gap(folder):
        p = load_checkpoint(folder)[0].state_dict()
        return max(float((p[k] - trained[k]).abs().max()) for k in head)

    train(TrainConfig(out=tmp_path / "warm", steps=1, init_from=out, seed=1, **kw))
    train(TrainConfig(out=tmp_path / "fresh", steps=1, init_from=ck, seed=1, **kw))
    warm_state = load_checkpoint(tmp_path / "warm")[1]
    assert warm_state["head_warm_start"] and warm_state["init_from"] == str(out)
    assert not load_checkpoint(tmp_path / "fresh")[1]["head_warm_start"]
    assert head_gap(tmp_path / "warm") < 1e-3 < 1e-2 < head_gap(tmp_path / "fresh")
    capsys.readouterr()
    assert main(["train", "--stage", "head", "--data", str(data), "--out", str(tmp_path / "c")]) == 2
    assert "--init-from" in capsys.readouterr().err
    # --symmetric-grasp: a warm start that reads the finger pads unordered, recorded in the config
    assert main(["train", "--stage", "head", "--symmetric-grasp", "--init-from", str(out), "--data", str(data),
                 "--out", str(tmp_path / "sym"), "--steps", "1", "--batch-size", "4", "--quiet"]) == 0
    sym_policy, sym_state, _ = load_checkpoint(tmp_path / "sym")
    assert sym_policy.cfg.symmetric_grasp and not policy.cfg.symmetric_grasp and sym_state["head_warm_start"]
    capsys.readouterr()
    assert main(["train", "--symmetric-grasp", "--data", str(data), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "--stage head" in capsys.readouterr().err
    assert main(["train", "--init-from", str(ck), "--data", str(data), "--out", str(tmp_path / "c")]) == 2
    assert main(["train", "--stage", "head", "--variant", "dp", "--init-from", str(ck), "--data", str(data),
                 "--out", str(tmp_path / "c"), "--quiet"]) == 2
    # the learned mode feeds such a head the robot's state and the lifted chain
    run = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(out),
                 "--seed", "4", "--time-limit", "1.0", "--out", str(run), "--quiet"]) == 0
    _ran_as_trained(run, out)


def test_the_select_stage_fine_tunes_selection_alone_and_resumes_exactly(ck, data, tmp_path, capsys):
    """`--stage select` trains only the selection MLP (on the frozen backbone's context): every
    other weight is the init's, bit for bit; 2 + 2 steps give the
    weights of 4; the checkpoint acts in closed loop."""

    import torch

    from coa_hybrid.cli import main
    from coa_hybrid.training.stages import TrainConfig, train
    from models.checkpoint import load_checkpoint, weights_sha256

    kw = dict(data=(data,), stage="select", init_from=ck, batch_size=8, val_every=2, quiet=True, lr=3e-3)
    train(TrainConfig(out=tmp_path / "s4", steps=4, **kw))
    train(TrainConfig(out=tmp_path / "s2", steps=2, **kw))
    train(TrainConfig(out=tmp_path / "s2", steps=4, resume=True, **kw))
    init = load_checkpoint(ck)[0].state_dict()
    p4, st4, _ = load_checkpoint(tmp_path / "s4")
    p22 = load_checkpoint(tmp_path / "s2")[0].state_dict()
    changed = set()
    for k, v in p4.state_dict().items():
        assert torch.equal(v, p22[k]), k
        if not torch.equal(v, init[k]):
            changed.add(k.split(".")[0])
    assert changed == {"select_head"}
    assert st4["stage"] == "select" and st4["init_sha256"] == weights_sha256(ck)
    assert st4["normalizer"] == load_checkpoint(ck)[1]["normalizer"]  # the backbone's statistics, kept
    assert set(st4["log"][0]["train"]) == {"select", "select_error", "total"}
    # the draws are balanced over (selection, fingers shut / part-closed / open) groups
    from coa_hybrid.data.windows import DemoWindows
    ds = DemoWindows(data, overlay=False)
    groups = ds.selection_groups(0.004, 0.04)
    assert st4["selection_groups"] == len(set(groups.tolist()) - {-1}) >= 2 and st4["contradicting_windows"] == 0
    sel = np.stack([ds[i]["select_mask"].numpy() for i in range(0, len(ds), 7)])
    g = groups[::7]
    for k in set(g.tolist()) - {-1}:  # one selection label per group
        assert len({tuple(r) for r in sel[g == k]}) == 1
    # a label that contradicts the fingers ("held", the fingers shut) is left out of the draws
    import shutil
    bad = tmp_path / "bad.h5"
    shutil.copy(data, bad)
    with h5py.File(bad, "r+") as f:
        g0 = f["data"][demo_names(f)[0]]
        g0["affordance"]["object_status"][3] = "held"
        g0["obs"]["proprio"][3, 7:9] = 0.0
    groups = DemoWindows(bad, overlay=False).selection_groups(0.004, 0.04)
    assert groups[3] == -1 and (groups >= 0).sum() == len(groups) - 1
    run = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint",
                 str(tmp_path / "s4"), "--seed", "4", "--time-limit", "0.8", "--out", str(run), "--quiet"]) == 0
    _ran_as_trained(run, tmp_path / "s4")
    capsys.readouterr()
    assert main(["train", "--stage", "select", "--data", str(data), "--out", str(tmp_path / "c")]) == 2
    assert "--init-from" in capsys.readouterr().err
    assert main(["train", "--stage", "head", "--resume", "--data", str(data), "--out", str(tmp_path / "s4"),
                 "--quiet"]) == 2
    assert "--stage select" in capsys.readouterr().err


def test_the_select_stage_can_give_the_selection_the_fingers_and_resumes_exactly(ck, data, tmp_path, capsys):
    """`--stage select --select-fingers` from a checkpoint whose selection reads the context only:
    the saved policy's selection also reads the finger widths (their weights trained from zero),
    everything but the selection MLP is the init's, 2 + 2 steps give the weights of 4, and the
    option is refused outside the select stage."""
    import torch

    from coa_hybrid.cli import main
    from coa_hybrid.training.stages import TrainConfig, train
    from models.checkpoint import load_checkpoint

    kw = dict(data=(data,), stage="select", init_from=ck, batch_size=8, val_every=2, quiet=True, lr=3e-3,
              select=SelectOptions(select_fingers=True))
    train(TrainConfig(out=tmp_path / "f4", steps=4, **kw))
    train(TrainConfig(out=tmp_path / "f2", steps=2, **kw))
    train(TrainConfig(out=tmp_path / "f2", steps=4, resume=True, **kw))
    init = load_checkpoint(ck)[0]
    assert not init.cfg.select_fingers
    p4 = load_checkpoint(tmp_path / "f4")[0]
    p22 = load_checkpoint(tmp_path / "f2")[0].state_dict()
    assert p4.cfg.select_fingers and p4.select_head[0].in_features == init.select_head[0].in_features + 2
    assert p4.select_head[0].weight[:, -2:].abs().sum() > 0  # the fingers' weights have moved off zero
    for k, v in p4.state_dict().items():
        assert torch.equal(v, p22[k]), k
        if not k.startswith("select_head."):
            assert torch.equal(v, init.state_dict()[k]), k
    capsys.readouterr()
    assert main(["train", "--stage", "chain", "--select-fingers", "--init-from", str(ck), "--data", str(data),
                 "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "--stage select" in capsys.readouterr().err


def test_the_chain_stage_fine_tunes_the_chain_keeps_the_head_and_resumes_exactly(ck, data, tmp_path, capsys):
    """`--stage chain` trains the backbone and chain head of a head-stage policy: the action head
    and its conditioning stay bit for bit, the chain moves; 2 + 2 steps give the weights of 4;
    a policy whose head reads the backbone is refused."""

    import torch

    from coa_hybrid.cli import main
    from coa_hybrid.training.stages import TrainConfig, train
    from models.checkpoint import load_checkpoint, weights_sha256

    head = tmp_path / "head"
    assert main(["train", "--stage", "head", "--init-from", str(ck), "--data", str(data), "--out", str(head),
                 "--steps", "2", "--batch-size", "4", "--quiet"]) == 0
    kw = dict(data=(data,), stage="chain", init_from=head, batch_size=8, val_every=2, quiet=True, lr=3e-3)
    train(TrainConfig(out=tmp_path / "c4", steps=4, **kw))
    train(TrainConfig(out=tmp_path / "c2", steps=2, **kw))
    train(TrainConfig(out=tmp_path / "c2", steps=4, resume=True, **kw))
    base, base_state, _ = load_checkpoint(head)
    init = base.state_dict()
    p4, st4, _ = load_checkpoint(tmp_path / "c4")
    p22 = load_checkpoint(tmp_path / "c2")[0].state_dict()
    changed = set()
    for k, v in p4.state_dict().items():
        assert torch.equal(v, p22[k]), k
        if p4.is_head_parameter(k):
            assert torch.equal(v, init[k]), k  # the action head, kept
        elif not torch.equal(v, init[k]):
            changed.add(k.split(".")[0])
    assert {"vision", "backbone", "locator", "select_head", "shape_head"} <= changed
    assert p4.cfg == base.cfg and st4["stage"] == "chain" and st4["init_sha256"] == weights_sha256(head)
    assert st4["normalizer"] == base_state["normalizer"]  # the head's action range and the backbone's statistics
    assert set(st4["log"][0]["train"]) == {"select", "geometry", "locate", "spatial_valid", "total"}
    # a head stage can start from it again (a warm start: the head carries over)
    train(TrainConfig(out=tmp_path / "h2", steps=1, data=(data,), stage="head", init_from=tmp_path / "c4",
                      batch_size=4, val_every=1, quiet=True))
    assert load_checkpoint(tmp_path / "h2")[1]["head_warm_start"]
    run = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint",
                 str(tmp_path / "c4"), "--seed", "4", "--time-limit", "0.8", "--out", str(run), "--quiet"]) == 0
    _ran_as_trained(run, tmp_path / "c4")
    capsys.readouterr()
    assert main(["train", "--stage", "chain", "--init-from", str(ck), "--data", str(data), "--out",
                 str(tmp_path / "c"), "--quiet"]) == 2
    assert "--stage head checkpoint" in capsys.readouterr().err


def test_grasp_features_give_the_wrist_turn_mod_half_a_turn_and_the_offset_at_cm_scale():
    """Feature set 2's grasp terms, on the front camera: (cos 2a, sin 2a) of the turn a from the
    gripper's closing axis to the finger pads' axis, whichever pad comes first and whichever way
    the (symmetric) gripper faces, with the pads lifted onto the grasp point's height even where
    their pixels read the table behind the object; and tanh(offset / FINE_SCALE)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from coa_hybrid.affordances.types import GraspAffordance
    from coa_hybrid.sim.env import Environment
    from coa_hybrid.tasks import make_task
    from coa_hybrid.policy.features import grasp_features, FINE_SCALE

    env = Environment(make_task("CleanTrash", obstacles=True))
    env.reset(0)
    cam = env.camera("front")  # it looks down at the table obliquely
    env.close()

    @settings(max_examples=60, deadline=None)
    @given(theta=st.floats(-np.pi, np.pi), phi=st.floats(-np.pi, np.pi), half_width=st.floats(0.01, 0.04),
           x=st.floats(0.35, 0.65), y=st.floats(-0.2, 0.2), off=st.floats(-0.1, 0.1))
    def check(theta, phi, half_width, x, y, off):
        centre = np.array([x, y, 0.03])
        d = half_width * np.array([np.cos(theta), np.sin(theta), 0.0])
        world = np.stack([centre, centre - d, centre + d])
        uv, _ = cam.project(world)
        table = cam.unproject(uv, cam.project(world - [0, 0, 0.03])[1])  # the pads' pixels at the table's depth
        grasp = GraspAffordance(points=tuple(map(tuple, uv)), world=tuple(map(tuple, [world[0], table[1], table[2]])))
        tcp = centre - np.array([off, 0.0, 0.0])
        axis = np.array([np.cos(phi), np.sin(phi), 0.0])
        f = grasp_features(grasp, cam, tcp, axis)
        lifted_mean = np.mean([world[0], table[1], table[2]], axis=0)  # as lifted by depth, unchanged
        np.testing.assert_allclose(f[:3], np.tanh((lifted_mean - tcp) / FINE_SCALE), atol=1e-5)
        np.testing.assert_allclose(f[3:], [np.cos(2 * (theta - phi)), np.sin(2 * (theta - phi))], atol=1e-4)
        swapped = GraspAffordance(points=(tuple(uv[0]), tuple(uv[2]), tuple(uv[1])),
                                  world=tuple(map(tuple, [world[0], table[2], table[1]])))
        np.testing.assert_allclose(grasp_features(swapped, cam, tcp, -axis), f, atol=1e-4)

    check()
    # a grasp of one point has no axis; a vertical closing axis has no horizontal turn
    one = GraspAffordance(points=((60.0, 70.0),), world=((0.5, 0.0, 0.03),))
    assert np.all(grasp_features(one, cam, np.array([0.5, 0.0, 0.03]), np.array([0.0, 1.0, 0.0]))[3:] == 0)
    assert np.all(grasp_features(one, cam, np.array([0.5, 0.0, 0.03]), np.array([0.0, 1.0, 0.0]), turn=True)[3:] == 0)


def test_the_natural_turn_picks_the_planners_branch_of_the_symmetric_grasp():
    """Feature set 3's turn d: it closes the gripper along the pads (d = a mod pi, the doubled
    angle's turn), it ends within a quarter turn of the natural yaw at the grasp point (the
    branch the planner takes, joint 7 mid-range), and whichever pad comes first it is the same."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from coa_hybrid.policy.action_space import home_tcp_yaw
    from coa_hybrid.policy.features import natural_turn
    from planners.poses import natural_yaw, top_down_pose, wrap

    @settings(max_examples=200, deadline=None)
    @given(theta=st.floats(-np.pi, np.pi), yaw=st.floats(-np.pi, np.pi), x=st.floats(0.3, 0.7),
           y=st.floats(-0.3, 0.3))
    def check(theta, yaw, x, y):
        pads = np.array([np.cos(theta), np.sin(theta)])
        grasp = np.array([x, y, 0.03])
        d = natural_turn(pads, yaw, grasp)
        assert -np.pi <= d < np.pi
        closing = top_down_pose(grasp, yaw + d)[:2, 1]  # the fingers' axis at the turned yaw
        assert abs(abs(float(closing @ pads)) - 1.0) < 1e-6  # along the pads, one way or the other
        assert abs(wrap(yaw + d - natural_yaw(grasp, home_tcp_yaw()))) <= np.pi / 2 + 1e-9
        assert abs(wrap(natural_turn(-pads, yaw, grasp) - d)) < 1e-9

    check()


def test_head_feature_set_2_extends_set_1_with_the_grasp_terms_and_what_the_chain_holds(data):
    from coa_hybrid.data.windows import HeadSamples
    from coa_hybrid.policy.features import FINE_SCALE, LIFT_SCALE

    base = DemoWindows(data).normalizer
    one = HeadSamples(data, base, quiet=True).arrays
    two = HeadSamples(data, base, quiet=True, head_features=2).arrays
    assert one["head_state"].shape[1] == 24 and two["head_state"].shape[1] == 31
    np.testing.assert_array_equal(two["head_state"][:, :24], one["head_state"])
    s, m = two["head_state"], two["select_mask"]
    np.testing.assert_array_equal(s[:, 29:31], m[:, 1:3].astype(np.float32))  # grasp, placement in the chain
    has = m[:, 1]
    assert has.any() and (~has).any() and np.all(s[~has, 24:29] == 0)
    np.testing.assert_allclose(s[has, 24:27], np.tanh(s[has, 18:21] / LIFT_SCALE / FINE_SCALE), atol=1e-5)
    # where the expert commands the close, its fingers line up with the labelled pads: no turn left
    with open_dataset(data) as f:
        grip = np.concatenate([f["data"][n]["actions"][:, 7] for n in demo_names(f)])
    closing = np.flatnonzero((grip[:-1] > 0.04) & (grip[1:] < 0.04)) + 1
    closing = closing[has[closing]]
    assert len(closing) and np.all(s[closing, 27] > 0.8)


def test_head_feature_set_3_extends_set_2_with_the_turn_on_the_planners_branch(data):
    from coa_hybrid.data.windows import HeadSamples

    base = DemoWindows(data).normalizer
    two = HeadSamples(data, base, quiet=True, head_features=2).arrays["head_state"]
    s = HeadSamples(data, base, quiet=True, head_features=3).arrays["head_state"]
    assert s.shape[1] == 33
    np.testing.assert_array_equal(s[:, :31], two)
    pads = np.any(s[:, 27:29] != 0, axis=1)
    assert pads.any() and np.all(s[~pads, 31:33] == 0)
    np.testing.assert_allclose(np.hypot(s[pads, 31], s[pads, 32]), 1.0, atol=1e-5)
    # the turn is the doubled angle's, on one branch: cos 2d = cos 2a
    np.testing.assert_allclose(2 * s[pads, 31] ** 2 - 1, s[pads, 27], atol=1e-4)
    # where the planner commands the close, no turn is left on its branch (d near 0, not near pi)
    with open_dataset(data) as f:
        grip = np.concatenate([f["data"][n]["actions"][:, 7] for n in demo_names(f)])
    closing = np.flatnonzero((grip[:-1] > 0.04) & (grip[1:] < 0.04)) + 1
    closing = closing[pads[closing]]
    assert len(closing) and np.all(s[closing, 31] > 0.8)


def test_head_features_pick_a_new_heads_state_features_and_a_fine_tune_keeps_them(data, ck, tmp_path, capsys):
    from models.checkpoint import load_checkpoint

    kw = ["--data", str(data), "--steps", "1", "--batch-size", "4", "--quiet"]
    two = tmp_path / "two"
    assert main(["train", "--stage", "head", "--head-features", "2", "--init-from", str(ck), "--out", str(two),
                 *kw]) == 0
    policy, state, _ = load_checkpoint(two)
    assert policy.cfg.head_features == 2 and policy.state_encoder[0].in_features == 31
    assert not state["head_warm_start"]
    # a fine-tune keeps the init's features and its head; asking for others trains a new head
    assert main(["train", "--stage", "head", "--init-from", str(two), "--out", str(tmp_path / "warm"), *kw]) == 0
    warm, warm_state, _ = load_checkpoint(tmp_path / "warm")
    assert warm.cfg.head_features == 2 and warm_state["head_warm_start"]
    assert main(["train", "--stage", "head", "--head-features", "1", "--init-from", str(two),
                 "--out", str(tmp_path / "one"), *kw]) == 0
    one, one_state, _ = load_checkpoint(tmp_path / "one")
    assert one.cfg.head_features == 1 and one.state_encoder[0].in_features == 24 and not one_state["head_warm_start"]
    # a larger set extends the init's head (its added inputs start at zero weight: models test)
    assert main(["train", "--stage", "head", "--head-features", "3", "--init-from", str(two),
                 "--out", str(tmp_path / "three"), *kw]) == 0
    three, three_state, _ = load_checkpoint(tmp_path / "three")
    assert three.cfg.head_features == 3 and three.state_encoder[0].in_features == 33 and three_state["head_warm_start"]
    assert three_state["normalizer"] == state["normalizer"]  # a warm start keeps the head's action range
    # the learned mode computes the features the head was trained on
    run = tmp_path / "run"
    assert main(["run", "--task", "CleanTrash", "--obstacles", "--mode", "learned", "--checkpoint", str(two),
                 "--seed", "4", "--time-limit", "0.6", "--out", str(run), "--quiet"]) == 0
    _ran_as_trained(run, two)
    capsys.readouterr()
    assert main(["train", "--head-features", "2", "--data", str(data), "--out", str(tmp_path / "c"), "--quiet"]) == 2
    assert "--stage head" in capsys.readouterr().err
    assert main(["train", "--stage", "head", "--head-features", "4", "--init-from", str(ck),
                 "--out", str(tmp_path / "c"), *kw]) == 2
    assert "1, 2, 3" in capsys.readouterr().err


def test_the_select_stage_can_learn_whole_patterns_from_uniform_draws(ck, data, tmp_path, capsys):
    """`--stage select --select-patterns --draws uniform` from a checkpoint with four selection
    bits: the saved policy selects over the 16 patterns (its last layer trained from the bits'
    product), everything but the selection MLP is the init's, the draws are recorded, and both
    options are refused outside the stages they change."""
    import torch

    from coa_hybrid.cli import main
    from coa_hybrid.training.stages import TrainConfig, train
    from models.checkpoint import load_checkpoint

    out = tmp_path / "p4"
    train(TrainConfig(data=(data,), out=out, stage="select", init_from=ck, batch_size=8, val_every=2, quiet=True,
                      lr=3e-3, steps=4, select=SelectOptions(select_patterns=True),
                      windows=WindowOptions(draws="uniform")))
    init = load_checkpoint(ck)[0]
    p4, st4, _ = load_checkpoint(out)
    assert p4.cfg.select_patterns and not init.cfg.select_patterns and p4.select_head[-1].out_features == 16
    widened = p4.widened_state(init.state_dict())
    assert not torch.equal(p4.select_head[-1].weight, widened["select_head.2.weight"])  # trained from there
    for k, v in p4.state_dict().items():
        if not k.startswith("select_head."):
            assert torch.equal(v, init.state_dict()[k]), k
    assert st4["draws"] == "uniform" and st4["train_config"]["select"]["select_patterns"]
    capsys.readouterr()
    assert main(["train", "--stage", "head", "--select-patterns", "--init-from", str(ck), "--data", str(data),
                 "--out", str(tmp_path / "h"), "--quiet"]) == 2
    assert "--stage select" in capsys.readouterr().err
    assert main(["train", "--stage", "head", "--draws", "uniform", "--init-from", str(ck), "--data", str(data),
                 "--out", str(tmp_path / "h"), "--quiet"]) == 2
    assert "--stage select or chain" in capsys.readouterr().err
    assert main(["train", "--stage", "select", "--draws", "rare", "--init-from", str(ck), "--data", str(data),
                 "--out", str(tmp_path / "h"), "--quiet"]) == 2
    assert "balanced" in capsys.readouterr().err


def test_window_draws_weigh_groups_balanced_or_alike_and_leave_out_contradictions():
    from coa_hybrid.training.stages import window_weights

    groups = np.array([0, 0, 0, 0, 1, -1, 2, 2])
    np.testing.assert_allclose(window_weights(groups, "uniform"), [1, 1, 1, 1, 1, 0, 1, 1])
    w = window_weights(groups, "balanced")
    np.testing.assert_allclose(w, [0.5, 0.5, 0.5, 0.5, 1, 0, 2 ** -0.5, 2 ** -0.5])
    # a group's share of the draws grows as the square root of its size
    assert w[groups == 0].sum() / w[groups == 2].sum() == pytest.approx(np.sqrt(4 / 2))

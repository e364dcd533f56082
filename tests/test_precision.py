"""bf16 training: the same gradients as fp32 on a real rollout, float32 bookkeeping, determinism."""
import dataclasses

import numpy as np
import pytest
import torch

from hmlib import storage
from hmlib import models, precision
from hmlib.config import PPOConfig, get_profile
from hmlib.ppo import PPOTrainer, compute_gae, policy_loss, value_loss
from hmlib.robots import load_robot_set
from hmlib.sim import VecEnv

torch.set_num_threads(1)
CFG = PPOConfig(n_envs=2, n_steps=16, n_epochs=1, minibatch_size=64, lr=3e-4, clip_coef=0.2)


def _trainer(method: str, prec: str, seed: int = 0, n_bodies: int = 3) -> PPOTrainer:
    bodies = load_robot_set("Walker-v0").train[:n_bodies]
    torch.manual_seed(seed)
    env = VecEnv("Walker-v0", bodies, copies=CFG.n_envs, seed=seed, threads=1)
    model = models.build(method, env.global_dim)
    tr = PPOTrainer(env, model, bodies, dataclasses.replace(CFG, precision=prec), seed=seed)
    tr.reset_envs(seed)
    return tr


@pytest.fixture(scope="module")
def rollout():
    """One real fp32 rollout (normalised observations) of 3 Walker bodies x 2 envs x 16 steps."""
    tr = _trainer("hm-d", "fp32")
    ro = tr.collect()
    tr.env.close()
    return ro, tr.body_ids


def _grads(model: models.ActorCritic, ro, body_ids, graphs) -> tuple[torch.Tensor, torch.Tensor]:
    """Flattened gradients of the PPO loss [actor params], [critic params] on the whole rollout."""
    T, E = ro.rewards.shape
    adv, ret = compute_gae(ro.rewards, ro.values, ro.dones, ro.last_value, 0.99, 0.95, ro.trunc_values)
    n = T * E
    ids = body_ids.repeat(T)
    model.zero_grad(set_to_none=True)
    lp, _, v = model.evaluate_actions(ro.nodes.reshape(n, 25, 8), ro.globals.reshape(n, -1), graphs[ids],
                                      ro.actions.reshape(n, 25))
    assert lp.dtype == v.dtype == torch.float32
    adv = adv.reshape(n)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    pg, _, _ = policy_loss(lp, ro.logprobs.reshape(n) + 0.05, adv, 0.2)   # ratio != 1: clipping active
    vl = value_loss(v, ro.values.reshape(n), ret.reshape(n), 0.2, True)
    (pg + 0.5 * vl).backward()
    flat = [torch.cat([p.grad.reshape(-1) for p in net.parameters() if p.grad is not None])
            for net in (model.actor, model.critic)]
    assert all(f.dtype == torch.float32 for f in flat)
    return flat[0], flat[1]


@pytest.mark.parametrize("method", models.METHODS)
def test_bf16_gradients_match_fp32_on_a_real_rollout(method, rollout):
    ro, body_ids = rollout
    torch.manual_seed(1)
    model = models.build(method, 2)
    graphs = model.graphs(load_robot_set("Walker-v0").train[:3])
    a32, c32 = _grads(model.set_precision("fp32"), ro, body_ids, graphs)
    a16, c16 = _grads(model.set_precision("bf16"), ro, body_ids, graphs)
    cos = torch.nn.functional.cosine_similarity
    ca, cc = float(cos(a32, a16, dim=0)), float(cos(c32, c16, dim=0))
    assert ca >= 0.99 and cc >= 0.99, f"cosine actor {ca:.4f}, critic {cc:.4f}"
    assert not torch.equal(a32, a16)  # bf16 really ran


def test_bf16_training_is_deterministic_and_keeps_float32_state():
    runs = []
    for _ in range(2):
        tr = _trainer("hm-d", "bf16", seed=3)
        assert tr.precision == "bf16" and tr.model.precision == "bf16"
        stats = tr.iterate()
        tr.env.close()
        runs.append((stats, tr.state_dict()))
    (s1, d1), (s2, d2) = runs
    assert s1.pg_loss == s2.pg_loss and s1.v_loss == s2.v_loss
    for k, v in d1["model"].items():
        assert v.dtype == torch.float32 or k == "log_std", k
        assert torch.equal(v, d2["model"][k]), k
    for st in d1["optimizer"]["state"].values():
        assert st["exp_avg"].dtype == torch.float32 and st["exp_avg_sq"].dtype == torch.float32


def test_bf16_and_fp32_differ_but_stay_close_after_one_iteration():
    out = {}
    for prec in ("fp32", "bf16"):
        tr = _trainer("hm-d", prec, seed=5)
        tr.iterate()
        tr.env.close()
        out[prec] = torch.cat([p.detach().reshape(-1) for p in tr.model.parameters()])
    d = (out["fp32"] - out["bf16"]).abs().max().item()
    assert 0 < d < 1e-2


def test_precision_setting_is_validated_and_resolved():
    with pytest.raises(ValueError, match="precision"):
        PPOConfig(precision="fp16")
    assert precision.resolve("fp32") == "fp32" and precision.resolve("bf16") == "bf16"
    expect = "bf16" if precision.cpu_bf16_flags() else "fp32"
    assert precision.resolve("auto", "cpu") == expect
    assert get_profile("cpu").ppo.precision == "auto" and get_profile("paper").ppo.precision == "auto"
    assert get_profile("smoke").ppo.precision == "fp32"


def test_bench_model_measures_both_precisions_side_by_side(capsys, monkeypatch):
    import json

    from hmlib.cli import main

    monkeypatch.setenv(precision.CPU_BF16_ENV, "1")        # as on a CPU with bf16 units, whatever this one has
    assert main(["bench", "model", "--method", "hm-d", "--batch", "8", "--infer-batch", "8", "--seconds", "0",
                 "--warmup", "0", "--threads", "1", "--precision", "both", "--repeats", "2"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()[-2:]]
    assert [x["precision"] for x in lines] == ["fp32", "bf16"]
    assert lines[1]["speedup_train"] > 0 and lines[1]["speedup_infer"] > 0 and lines[1]["repeats"] == 2


def test_bench_train_runs_both_precisions_and_reports_them(capsys, monkeypatch):
    import json

    from hmlib.cli import main

    monkeypatch.setenv(precision.CPU_BF16_ENV, "1")
    assert main(["bench", "train", "--method", "hm-d", "--profile", "smoke", "--threads", "1", "--no-eval",
                 "--precision", "both"]) == 0
    lines = [json.loads(x) for x in capsys.readouterr().out.strip().splitlines()[-2:]]
    assert [x["precision"] for x in lines] == ["fp32", "bf16"]
    assert lines[1]["speedup_vs_fp32"] > 0 and lines[1]["fp32_seconds_per_iteration"] == lines[0]["seconds_per_iteration"]


@pytest.mark.parametrize("bench", ["model", "train"])
def test_benchmarks_skip_emulated_bf16_in_one_line_unless_forced(bench, capsys, monkeypatch):
    import json

    from hmlib.cli import main

    monkeypatch.setenv(precision.CPU_BF16_ENV, "0")        # as on a CPU without bf16 units
    args = (["bench", "model", "--method", "amorpheus", "--batch", "4", "--infer-batch", "4", "--seconds", "0",
             "--warmup", "0", "--threads", "1"] if bench == "model" else
            ["bench", "train", "--method", "amorpheus", "--profile", "smoke", "--threads", "1", "--no-eval"])
    for asked in ("both", "bf16"):
        assert main(args + ["--precision", asked]) == 0
        out = capsys.readouterr().out.strip().splitlines()
        notes = [x for x in out if "no bf16 units" in x]
        lines = [json.loads(x) for x in out if x.startswith("{")]
        assert len(notes) == 1 and "--force-bf16" in notes[0]
        assert [x["precision"] for x in lines] == ["fp32"]
    assert main(args + ["--precision", "bf16", "--force-bf16"]) == 0
    out = capsys.readouterr().out.strip().splitlines()
    assert [json.loads(x)["precision"] for x in out if x.startswith("{")] == ["bf16"]


def test_the_bf16_units_detection_can_be_overridden(monkeypatch):
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ())
    monkeypatch.delenv(precision.CPU_BF16_ENV, raising=False)
    assert not precision.cpu_has_bf16() and precision.resolve("auto") == "fp32"
    monkeypatch.setenv(precision.CPU_BF16_ENV, "1")
    assert precision.cpu_has_bf16() and precision.resolve("auto") == "bf16"
    monkeypatch.setattr(precision, "cpu_bf16_flags", lambda: ("amx_bf16",))
    monkeypatch.setenv(precision.CPU_BF16_ENV, "0")
    assert precision.resolve("auto") == "fp32" and precision.resolve("bf16") == "bf16"   # explicit is obeyed
    monkeypatch.setenv(precision.CPU_BF16_ENV, "yes")
    with pytest.raises(ValueError, match="HMLIB_CPU_BF16 must be 1 or 0"):
        precision.cpu_has_bf16()


def test_bench_train_timed_steps_scales_a_cut_update_to_the_full_one(capsys):
    import json

    from hmlib.cli import main

    # smoke with these overrides: 3 envs x 16 steps = 48 samples, minibatch 8: 6 steps per epoch, 12 in all
    prof = "smoke+minibatch_size=8+n_epochs=2"
    assert main(["bench", "train", "--method", "amorpheus", "--profile", prof, "--threads", "1", "--no-eval",
                 "--precision", "fp32", "--timed-steps", "2"]) == 0
    line = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert line["timed_gradient_steps"] == 2 and line["gradient_steps"] == 12 and line["timed_epochs"] == 1
    with pytest.raises(SystemExit, match="not both"):
        main(["bench", "train", "--profile", prof, "--timed-steps", "2", "--timed-epochs", "1"])
    with pytest.raises(SystemExit, match=">= 1"):
        main(["bench", "train", "--profile", prof, "--timed-steps", "0"])


class _Killed(RuntimeError):
    pass


def test_a_resumed_run_goes_on_in_the_precision_of_the_machine_and_records_it(tmp_path, monkeypatch, capsys):
    import csv

    import hmlib.experiments as ex

    kw = dict(profile="smoke+precision=auto", results_dir=tmp_path / "results", checkpoint_dir=tmp_path / "ck",
              threads=1, progress=False, robots="hmlib", iterations=4)
    real = PPOTrainer.iterate

    def killed_after_two(self):                      # the run dies after its iteration-2 checkpoint
        if self.iteration >= 2:
            raise _Killed()
        return real(self)

    monkeypatch.setenv(precision.CPU_BF16_ENV, "1")  # started on a CPU with bf16 units
    monkeypatch.setattr(PPOTrainer, "iterate", killed_after_two)
    with pytest.raises(_Killed):
        ex.train("Walker-v0", "amorpheus", 0, **kw)
    monkeypatch.setattr(PPOTrainer, "iterate", real)
    ck_dir = storage.checkpoint_path(tmp_path / "ck", kw["profile"], "Walker-v0", "amorpheus", 0, robots="hmlib")
    ck = storage.load_checkpoint(ck_dir / "latest.pt")
    assert ck["precision"] == "bf16" and ck["iteration"] == 2
    assert all(v.dtype == torch.float32 for k, v in ck["trainer"]["model"].items() if v.is_floating_point())
    monkeypatch.setenv(precision.CPU_BF16_ENV, "0")  # the same work tree on a CPU without bf16 units
    capsys.readouterr()
    path = ex.train("Walker-v0", "amorpheus", 0, resume=True, **kw)
    assert "trained in bf16; this machine computes in fp32" in capsys.readouterr().out
    with open(path) as f:
        rows = list(csv.DictReader(f))
    by_iteration = {int(r["iteration"]): r["precision"] for r in rows}
    assert by_iteration == {0: "bf16", 2: "bf16", 4: "fp32"}
    assert storage.load_checkpoint(ck_dir / "latest.pt")["precision"] == "fp32"


@pytest.mark.slow
def test_bench_learning_runs_the_three_runs_and_plots(tmp_path, capsys):
    import json

    from hmlib.cli import main

    args = ["bench", "learning", "--profile", "smoke", "--iterations", "2", "--threads", "1",
            "--results-dir", str(tmp_path / "r"), "--checkpoint-dir", str(tmp_path / "ck"),
            "--figures-dir", str(tmp_path / "f")]
    assert main(args) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert (tmp_path / "f" / "precision_check.png").exists()
    det = out["deterministic"]
    assert det["iterations"] == [0, 2] and len(det["bf16_seed0"]) == 2 and isinstance(det["all_inside"], bool)
    assert main(args + ["--plot-only"]) == 0          # complete runs are read, not rerun


def test_within_spread_checks_each_seed_and_the_seed_mean():
    import pandas as pd

    from hmlib.bench.learning import within_spread

    rows = [("fp32", 0, 0, 1.0), ("fp32", 1, 0, 2.0), ("fp32", 0, 10, 3.0), ("fp32", 1, 10, 5.0),
            ("bf16", 0, 0, 0.4), ("bf16", 1, 0, 2.2), ("bf16", 0, 10, 2.5), ("bf16", 1, 10, 6.9)]
    cv = pd.DataFrame(rows, columns=["precision", "seed", "iteration", "deterministic"])
    out = within_spread(cv, "deterministic")
    assert out["fp32_min"] == [1.0, 3.0] and out["fp32_max"] == [2.0, 5.0]
    assert out["inside_band_seed0"] == [False, True]      # 0.4 < 1.0 - 0.5; 2.5 >= 3.0 - 1.0
    assert out["inside_band_seed1"] == [True, False]      # 6.9 > 5.0 + 1.0
    assert not out["all_inside"]
    assert out["bf16_mean"] == [1.3, 4.7] and out["mean_inside_band"] == [True, True]


# ----------------------------------------------------------------------------- trained models in use


def _bf16_trained_policy(tmp_path):
    """A policy file whose run trained in bf16 (untrained weights; tests/_policy_files.py)."""
    from _policy_files import fake_checkpoint

    from hmlib import experiments as ex
    from hmlib import policies

    ck, _ = fake_checkpoint("Walker-v0", "hm-d")
    ck["precision"] = "bf16"
    prof = get_profile("smoke")
    path = tmp_path / "seed0.pt"
    storage.save_checkpoint(path, policies.from_checkpoint(ck, ex.robot_bodies("Walker-v0", "train", prof.n_train_bodies),
                                                      ex.robot_bodies("Walker-v0", "unseen", prof.n_unseen_bodies)))
    return path


def test_a_policy_computes_in_the_precision_of_the_machine_not_of_its_file(tmp_path, monkeypatch, capsys):
    from hmlib import policies

    path = _bf16_trained_policy(tmp_path)
    monkeypatch.setenv(precision.CPU_BF16_ENV, "0")          # a CPU without bf16 units
    pol = policies.load(path)
    assert pol.precision == "fp32" and pol.model.precision == "fp32" and pol.trained_precision == "bf16"
    assert "computing in fp32" in repr(pol)
    monkeypatch.setenv(precision.CPU_BF16_ENV, "1")          # a CPU with them
    assert policies.load(path).precision == "bf16"
    assert policies.load(path, precision="fp32").precision == "fp32"
    monkeypatch.setenv(precision.CPU_BF16_ENV, "0")
    capsys.readouterr()
    precision._said.clear()
    assert policies.load(path, precision="bf16").precision == "bf16"   # asked for: obeyed, and said
    assert "emulates it" in capsys.readouterr().err
    with pytest.raises(ValueError, match="unknown precision"):
        policies.load(path, precision="fp16")


def test_evaluate_gallery_zeroshot_and_attention_take_a_precision(tmp_path, monkeypatch, capsys):
    from hmlib.cli import main

    path = _bf16_trained_policy(tmp_path)
    monkeypatch.setenv(precision.CPU_BF16_ENV, "0")
    assert main(["evaluate", "--policy", str(path), "--max-steps", "3", "--threads", "1"]) == 0
    assert "computing in fp32" in capsys.readouterr().out
    assert main(["evaluate", "--policy", str(path), "--max-steps", "3", "--threads", "1", "--precision",
                 "bf16"]) == 0
    assert "computing in bf16" in capsys.readouterr().out
    from hmlib.cli import build_parser

    for cmd in (["gallery"], ["zeroshot", "--task", "Walker-v0", "--method", "hm-d"], ["attention"]):
        args = build_parser(cmd).parse_args(cmd)
        assert args.precision == "auto"
        assert build_parser(cmd).parse_args(cmd + ["--precision", "fp32"]).precision == "fp32"


def test_a_policys_fp32_and_bf16_actions_stay_close():
    """The committed Walker-v0 HM-D policy's mean actions on its own bodies' observations: bf16 and
    fp32 differ (bf16 keeps 8 bits of mantissa) by less than the bound the README states."""
    from pathlib import Path

    from hmlib import policies

    path = Path(__file__).resolve().parents[1] / "results/policies/cpu/paper/Walker-v0/hm-d/seed0.pt"
    if not path.is_file():
        pytest.skip("the committed policy is not in this tree")
    pol = policies.load(path, precision="fp32")
    bodies = pol.bodies("train")[:4]
    env = VecEnv("Walker-v0", bodies, copies=1, seed=0, threads=1)
    obs = env.reset(seed=0)
    nodes, glob = [], []
    for _ in range(30):                                       # observations along a short fp32 rollout
        nodes.append(obs.nodes.copy())
        glob.append(obs.globals.copy())
        obs, *_ = env.step(pol.act(obs.nodes, obs.globals, bodies))
    env.close()
    nodes, glob = np.concatenate(nodes), np.concatenate(glob)
    many = [b for _ in range(30) for b in bodies]
    a32 = pol.act(nodes, glob, many)
    a16 = pol.set_precision("bf16").act(nodes, glob, many)
    diff = np.abs(a16 - a32)
    assert 0 < diff.max() < 0.05, f"max |bf16 - fp32| = {diff.max():.4f}"
    assert diff.mean() < 0.005, f"mean |bf16 - fp32| = {diff.mean():.5f}"

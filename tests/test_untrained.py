"""`bench untrained`: the return of an untrained policy's action noise, and the reference body pools."""
import json
import random
from pathlib import Path

import numpy as np
import pytest

from hmlib.bench import untrained
from hmlib.cli import main
from hmlib.morphology import similarity_matrix
from hmlib.policies import catcher_eval_offsets, read_bodies
from hmlib.robots import load_robot_set

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "hmlib" / "data" / "robots" / "reference"


def _zero_action_return(task, body):
    from hmlib.sim import VecEnv

    env = VecEnv(task, [body], copies=1, seed=0, threads=1)
    env.reset(seed=0)
    total = 0.0
    for _ in range(env.max_episode_steps):
        _obs, reward, terminated, truncated, _info = env.step(np.zeros((1, 25)))
        total += float(reward[0])
        if terminated[0] or truncated[0]:
            break
    return total


def test_noise_returns_are_per_body_and_episode_repeatable_and_std_0_is_the_mean_action():
    bodies = load_robot_set("Walker-v0").train[:2]
    ret, early = untrained.noise_returns("Walker-v0", bodies, episodes=2, std=0.9, seed=3, threads=1)
    assert ret.shape == early.shape == (2, 2) and early.dtype == bool
    again, _ = untrained.noise_returns("Walker-v0", bodies, episodes=2, std=0.9, seed=3, threads=1)
    np.testing.assert_array_equal(ret, again)                      # same seed, same numbers
    assert ret[0, 0] != ret[0, 1]                                  # the copies draw their own noise
    still, _ = untrained.noise_returns("Walker-v0", bodies[:1], episodes=1, std=0.0, threads=1)
    assert still[0, 0] == pytest.approx(_zero_action_return("Walker-v0", bodies[0]), abs=1e-12)


def test_catcher_offsets_are_the_evaluations_or_evogyms_whole_range():
    from hmlib.policies import EVAL_SEED
    from hmlib.sim.env import draw_catcher_offsets

    fixed = catcher_eval_offsets(2)
    assert fixed.tolist() == [list(draw_catcher_offsets(random.Random(EVAL_SEED + j))) for j in range(2)]
    grid = untrained.offset_grid()
    assert grid.shape == (66, 2) and len({tuple(o) for o in grid.tolist()}) == 66
    assert grid[:, 0].min() == -6 and grid[:, 0].max() == 4 and grid[:, 1].min() == 0 and grid[:, 1].max() == 5
    body = load_robot_set("Catcher-v0").train[:1]
    a, _ = untrained.noise_returns("Catcher-v0", body, episodes=2, std=0.0, offsets=grid[:2], threads=1)
    b, _ = untrained.noise_returns("Catcher-v0", body, episodes=1, std=0.0, offsets=grid[1:2], threads=1)
    assert a[0, 1] == pytest.approx(b[0, 0], abs=1e-12)             # an episode's offset, not its index, decides


def test_bad_arguments_are_refused_before_any_simulation(tmp_path, capsys):
    body = load_robot_set("Walker-v0").train[:1]
    with pytest.raises(ValueError, match="Catcher-v0 only"):
        untrained.noise_returns("Walker-v0", body, episodes=1, offsets=np.zeros((1, 2)))
    with pytest.raises(ValueError, match=r"offsets must be \[episodes=2, 2\]"):
        untrained.noise_returns("Catcher-v0", body, episodes=2, offsets=np.zeros((1, 2)))
    with pytest.raises(ValueError, match="episodes must be >= 1"):
        untrained.noise_returns("Walker-v0", body, episodes=0)
    bad = tmp_path / "bodies.json"
    bad.write_text(json.dumps([["33333", "00000", "00000", "00000", "33333"]]))   # two pieces
    assert main(["bench", "untrained", "--task", "Walker-v0", "--bodies", str(bad)]) == 2
    assert "body 0" in capsys.readouterr().err


def test_the_command_prints_a_line_per_body_and_the_summary_last(tmp_path, capsys):
    path = tmp_path / "one.json"
    path.write_text(json.dumps([["33333", "33333", "33033", "33033", "33033"]]))
    assert main(["bench", "untrained", "--task", "Catcher-v0", "--bodies", str(path), "--episodes", "2",
                 "--std", "0", "--threads", "1"]) == 0
    lines = capsys.readouterr().out.strip().splitlines()
    out = json.loads(lines[-1])
    assert lines[0].startswith("body  0 33333 33333 33033 33033 33033: mean return")
    assert out["catcher_offsets"] == "eval" and out["episodes"] == 2 and out["n_bodies"] == 1
    assert sorted(out["offsets"]) == sorted(f"{ox},{oy}" for ox, oy in catcher_eval_offsets(2).tolist())
    assert out["mean_return"] == pytest.approx(np.mean(list(out["offsets"].values())), abs=1e-3)


@pytest.mark.parametrize("task", ["UpStepper-v0", "Catcher-v0"])
def test_the_reference_pools_are_valid_bodies_that_break_the_diversity_rule(task):
    doc = json.loads((REFERENCE / f"{task}.json").read_text())
    assert doc["task"] == task and "BFUCP" in doc["source"]
    train, unseen = read_bodies(REFERENCE / f"{task}.json", "train"), read_bodies(REFERENCE / f"{task}.json", "unseen")
    assert len(train) == 15 and len(unseen) == 10
    sim = similarity_matrix(train + unseen)
    np.fill_diagonal(sim, 0.0)
    assert sim.max() >= 0.7                       # why they are a reference, not a training set (the file says so)

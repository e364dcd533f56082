"""Robot sets: the committed sets load and obey the rules; loading rejects bad files; gaits."""
import json

import numpy as np
import pytest

from hmlib import TASKS
from hmlib import morphology as M
from hmlib import robots as R


@pytest.mark.parametrize("task", TASKS)
def test_committed_sets_load_and_obey_the_rules(task):
    rs = R.load_robot_set(task)
    assert len(rs.train) == 15 and len(rs.unseen) == 10
    bodies = rs.bodies
    for b in bodies:
        assert b.shape == (5, 5) and b.dtype == np.int64
        M.validate_body(b)
    sim = M.similarity_matrix(bodies)
    assert (sim[~np.eye(25, dtype=bool)] < 0.7).all()
    assert rs.seed == 0 and rs.parameters["candidates"] >= 25
    assert np.isfinite(rs.train_scores).all() and np.isfinite(rs.unseen_scores).all()


def _write(tmp_path, doc, task="Walker-v0"):
    p = tmp_path / f"{task}.json"
    p.write_text(doc if isinstance(doc, str) else json.dumps(doc))
    return p


def _good_doc():
    rs = R.load_robot_set("Walker-v0")
    return json.loads(R.robot_set_path("Walker-v0").read_text()), rs


def test_load_rejects_missing_corrupt_and_rule_breaking_files(tmp_path):
    with pytest.raises(ValueError, match="no robot set"):
        R.load_robot_set("Walker-v0", tmp_path / "nope.json")
    with pytest.raises(ValueError, match="JSON"):
        R.load_robot_set("Walker-v0", _write(tmp_path, "{not json"))
    with pytest.raises(ValueError, match="unknown task"):
        R.load_robot_set("Flyer-v0")
    doc, _ = _good_doc()
    assert len(R.load_robot_set("Walker-v0", _write(tmp_path, doc)).train) == 15
    bad = json.loads(json.dumps(doc))
    bad["task"] = "Pusher-v0"
    with pytest.raises(ValueError, match="not 'Walker-v0'"):
        R.load_robot_set("Walker-v0", _write(tmp_path, bad))
    bad = json.loads(json.dumps(doc))
    bad["version"] = 99
    with pytest.raises(ValueError, match="version"):
        R.load_robot_set("Walker-v0", _write(tmp_path, bad))
    bad = json.loads(json.dumps(doc))
    del bad["train"][0]
    with pytest.raises(ValueError, match="expected 15"):
        R.load_robot_set("Walker-v0", _write(tmp_path, bad))
    bad = json.loads(json.dumps(doc))
    bad["unseen"][0]["body"] = bad["train"][0]["body"]          # a duplicate breaks the 70% rule
    with pytest.raises(ValueError, match="share"):
        R.load_robot_set("Walker-v0", _write(tmp_path, bad))
    bad = json.loads(json.dumps(doc))
    bad["train"][3]["body"] = [[0] * 5] * 4 + [[1, 1, 0, 0, 0]]  # no actuator
    with pytest.raises(ValueError, match="body 3"):
        R.load_robot_set("Walker-v0", _write(tmp_path, bad))
    bad = json.loads(json.dumps(doc))
    del bad["train"][2]["score"]
    with pytest.raises(ValueError, match="malformed"):
        R.load_robot_set("Walker-v0", _write(tmp_path, bad))


def test_gait_actions_only_on_actuators_and_bounded():
    body = np.array([[3, 4, 1, 2, 0]] + [[0] * 5] * 4)
    gaits = np.array([[20.0, 0.4, 1.0, 0.5, 2.0]])
    ph = R.gait_phases([body], gaits)
    assert np.isnan(ph[0, 2:]).all() and np.isfinite(ph[0, :2]).all()
    acts = np.stack([R.gait_actions(t, ph, gaits) for t in range(40)])
    assert (acts[:, 0, 2:] == 0).all()
    assert np.abs(acts).max() <= 0.4 + 1e-12 and np.abs(acts[:, 0, :2]).max() > 0.3
    # a period of 20 steps repeats
    assert np.allclose(acts[0], acts[20])


def test_selection_keeps_best_diverse_and_splits_by_seed():
    rng = __import__("random").Random(5)
    bodies = [M.sample_body(rng) for _ in range(60)]
    bodies[1] = bodies[0].copy()                     # duplicate of the best: must be skipped
    scores = np.linspace(1.0, 0.0, 60)
    cfg = R.ScreenConfig(candidates=60, keep_fraction=0.5)
    train, unseen, info = R.select(bodies, scores, cfg, seed=3)
    chosen = train + unseen
    assert len(train) == 15 and len(unseen) == 10 and len(set(chosen)) == 25
    assert 0 in chosen and 1 not in chosen
    assert max(chosen) < 30                         # only the best half
    assert (train, unseen) == R.select(bodies, scores, cfg, seed=3)[:2]
    assert set(R.select(bodies, scores, cfg, seed=4)[0]) != set(train)
    with pytest.raises(ValueError):
        R.select(bodies[:20], scores[:20], R.ScreenConfig(candidates=25), seed=0)


def test_generate_end_to_end_small(tmp_path):
    cfg = R.ScreenConfig(candidates=30, gaits=2, rounds=2, horizon=10)
    rs = R.generate("Walker-v0", seed=1, cfg=cfg)
    path = R.save_robot_set(rs, tmp_path)
    back = R.load_robot_set("Walker-v0", path)
    assert all((a == b).all() for a, b in zip(back.bodies, rs.bodies))
    again = R.generate("Walker-v0", seed=1, cfg=cfg)
    assert all((a == b).all() for a, b in zip(again.bodies, rs.bodies))
    assert np.allclose(again.train_scores, rs.train_scores)


@pytest.mark.parametrize("task", ["Walker-v0", "Pusher-v0", "Carrier-v0"])
def test_paper_sets_load_obey_the_rules_and_carry_provenance(task):
    rs = R.load_robot_set(task, robots="paper")
    assert rs.robots == "paper" and len(rs.train) == 15 and len(rs.unseen) == 10
    for b in rs.bodies:
        assert b.shape == (5, 5) and b.dtype == np.int64
        M.validate_body(b)
    sim = M.similarity_matrix(rs.bodies)
    assert (sim[~np.eye(25, dtype=bool)] < 0.7).all()
    assert "BFUCP" in rs.meta["source"] and "inferred" in rs.meta["why"]
    shared = R.DATA_DIR.parents[2].parent / "shared" / "robots" / "paper" / f"{task}.json"
    doc = json.loads((R.PAPER_DIR / f"{task}.json").read_text())
    assert [R.body_rows(b) for b in rs.train] == doc["train"]        # 0..14 train, as in the file
    if shared.is_file():                                              # the developers' copy: identical
        assert json.loads(shared.read_text()) == doc
    generated = R.load_robot_set(task)                                # default of load_robot_set: ours
    assert generated.robots == "hmlib" and R.body_rows(generated.train[0]) != R.body_rows(rs.train[0])


def test_robot_set_choice_resolves_and_refuses():
    assert R.paper_tasks() == ("Walker-v0", "Pusher-v0", "Carrier-v0")
    assert R.resolve_robots("Walker-v0") == R.resolve_robots("Walker-v0", "default") == "paper"
    assert R.resolve_robots("Catcher-v0") == "hmlib" and R.resolve_robots("Walker-v0", "hmlib") == "hmlib"
    with pytest.raises(ValueError, match="UpStepper-v0 has no paper robot set; the tasks that have one: "
                                         "Walker-v0, Pusher-v0, Carrier-v0"):
        R.resolve_robots("UpStepper-v0", "paper")
    with pytest.raises(ValueError, match="unknown robot set 'ours'; known: paper, hmlib"):
        R.resolve_robots("Walker-v0", "ours")
    with pytest.raises(ValueError, match="has no paper robot set"):
        R.load_robot_set("Catcher-v0", robots="paper")


def test_paper_set_file_is_validated(tmp_path):
    doc = json.loads((R.PAPER_DIR / "Walker-v0.json").read_text())
    doc["unseen"][0] = doc["train"][0]
    p = tmp_path / "Walker-v0.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="share"):
        R.load_robot_set("Walker-v0", p, robots="paper")
    del doc["source"]
    p.write_text(json.dumps(doc))
    with pytest.raises(ValueError, match="malformed"):
        R.load_robot_set("Walker-v0", p, robots="paper")

"""`bench fit`: the supervised screen of model variants on a teacher policy's rollout."""
import json

import numpy as np
import pytest
import torch

from _policy_files import fake_policy
from hmlib.bench import fit
from hmlib.cli import main


def test_reward_to_go_is_discounted_and_cut_at_episode_ends():
    rewards = np.array([[1.0, 2.0], [1.0, 0.0], [1.0, 4.0]])          # [S=3, E=2]
    dones = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0]])
    out = fit.discounted_to_go(rewards, dones, 0.5)
    np.testing.assert_allclose(out[:, 0], [1.5, 1.0, 1.0])               # env 0 ended at step 1
    np.testing.assert_allclose(out[:, 1], [2.0 + 0.5 * 0.0 + 0.25 * 4.0, 2.0, 4.0])


def test_the_last_copies_of_each_body_are_held_out():
    np.testing.assert_array_equal(fit.held_out_envs(np.array([0, 0, 0, 1, 1, 1]), 1),
                                  [False, False, True, False, False, True])
    with pytest.raises(ValueError, match="leaves no training copy"):
        fit.held_out_envs(np.array([0, 0, 1, 1]), 2)


def test_r_squared_of_perfect_mean_and_masked_predictions():
    target = torch.tensor([[1.0, 2.0, 3.0], [4.0, 5.0, 6.0]])
    assert fit.r_squared(target, target) == pytest.approx(1.0)
    assert fit.r_squared(torch.full_like(target, 3.5), target) == pytest.approx(0.0)
    weight = torch.tensor([[1.0, 1.0, 0.0], [1.0, 1.0, 0.0]])
    wild = target.clone()
    wild[:, 2] = 1e6                                                    # masked entries do not count
    assert fit.r_squared(wild, target, weight) == pytest.approx(1.0)
    assert np.isnan(fit.r_squared(torch.zeros(3), torch.ones(3)))


def test_variant_specs_are_lists_of_overrides():
    assert fit.variant_overrides("base") == []
    assert fit.variant_overrides("model.pos_std=1.0, lr=0.001") == ["model.pos_std=1.0", "lr=0.001"]


def _fit(tmp_path, capsys, *extra):
    path = fake_policy(tmp_path / "results", "Walker-v0", "hm-d")
    argv = ["bench", "fit", "--policy", str(path), "--method", "amorpheus", "--profile", "smoke", "--copies", "3",
            "--holdout", "1", "--rollout-steps", "6", "--horizon", "4", "--threads", "1", *extra]
    code = main(argv)
    out = capsys.readouterr()
    return code, out


def test_the_screen_fits_every_variant_from_the_same_data_and_repeats_itself(tmp_path, capsys):
    args = ("--variants", "base", "lr=0.003", "--steps", "30", "--eval-every", "15")
    code, out = _fit(tmp_path, capsys, *args)
    assert code == 0, out.err
    res = json.loads(out.out.strip().splitlines()[-1])
    assert res["bench"] == "fit" and res["samples"] == 3 * 3 * 6 and res["held_out"] == 3 * 6
    assert set(res["variants"]) == {"smoke", "smoke+lr=0.003"}
    base = res["variants"]["smoke"]["seed0"]
    assert base["step"] == [0, 15, 30]
    assert base["actor_r2"][0] < base["actor_r2"][1] < base["actor_r2"][2]   # fitting moves it to the targets
    assert res["variants"]["smoke+lr=0.003"]["seed0"]["actor_r2"][0] == base["actor_r2"][0]   # same init
    again = json.loads(_fit(tmp_path, capsys, *args)[1].out.strip().splitlines()[-1])

    def scores(r):
        return {k: {m: v["seed0"][m] for m in ("actor_r2", "critic_r2")} for k, v in r["variants"].items()}

    assert scores(again) == scores(res)


def test_each_init_seed_is_a_fit_of_its_own(tmp_path, capsys):
    code, out = _fit(tmp_path, capsys, "--init-seeds", "0", "1", "--steps", "2", "--eval-every", "2")
    assert code == 0, out.err
    fits = json.loads(out.out.strip().splitlines()[-1])["variants"]["smoke"]
    assert set(fits) == {"seed0", "seed1"} and fits["seed0"]["actor_r2"][0] != fits["seed1"]["actor_r2"][0]


@pytest.mark.parametrize("extra, message", [
    (("--variants", "model.no_such_option=1"), "unknown option"),
    (("--steps", "0"), "--steps must be >= 1"),
    (("--holdout", "3"), "leaves no training copy"),
])
def test_bad_arguments_are_refused_before_any_fit(tmp_path, capsys, extra, message):
    code, out = _fit(tmp_path, capsys, *extra)
    assert code == 2 and message in out.err

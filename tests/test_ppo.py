"""PPO pieces on small hand-made tensors: GAE (with truncation), losses, normalisers, config."""
import math

import numpy as np
import pytest
import torch

from hmlib.config import PROFILES, PPOConfig, get_profile, parse_overrides, profile_with_overrides, threads_from_env
from hmlib.ppo import (ObsNormalizer, RewardScaler, RunningMeanStd, compute_gae, normalize_advantages, policy_loss,
                       value_loss)


# ----------------------------------------------------------------------------- GAE


def _gae_case():
    # T = 3 steps, E = 2 envs, gamma = lambda = 0.5.
    # env 0: truncated (time limit) at t = 1 with V(final_obs) = 4; env 1: terminated at t = 2.
    rewards = torch.tensor([[1.0, 0.0], [2.0, 0.0], [3.0, 1.0]])
    values = torch.tensor([[0.5, 1.0], [1.0, 1.0], [1.5, 1.0]])
    dones = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    trunc_values = torch.tensor([[0.0, 0.0], [4.0, 0.0], [0.0, 0.0]])
    last_value = torch.tensor([2.0, 5.0])
    return rewards, values, dones, trunc_values, last_value


def test_gae_hand_computed_with_truncation():
    rewards, values, dones, trunc_values, last_value = _gae_case()
    adv, ret = compute_gae(rewards, values, dones, last_value, 0.5, 0.5, trunc_values)
    # env 0: A2 = 3 + .5*2 - 1.5 = 2.5; A1 = (2 + .5*4) - 1 = 3 (chain cut, bootstrapped);
    #        A0 = (1 + .5*1 - .5) + .25*3 = 1.75
    # env 1: A2 = 1 - 1 = 0 (terminal: last_value ignored); A1 = .5 - 1 = -.5; A0 = -.5 + .25*(-.5) = -.625
    expect = torch.tensor([[1.75, -0.625], [3.0, -0.5], [2.5, 0.0]])
    assert torch.allclose(adv, expect)
    assert torch.allclose(ret, expect + values)


def test_gae_truncation_as_terminal_without_bootstrap():
    rewards, values, dones, _, last_value = _gae_case()
    adv, _ = compute_gae(rewards, values, dones, last_value, 0.5, 0.5, None)
    assert adv[1, 0].item() == pytest.approx(2.0 - 1.0)
    assert adv[0, 0].item() == pytest.approx(1.0 + 0.25 * 1.0)


def test_gae_lambda_one_is_discounted_return_minus_value():
    T = 5
    r = torch.arange(1.0, T + 1).reshape(T, 1)
    v = torch.full((T, 1), 0.3)
    adv, ret = compute_gae(r, v, torch.zeros(T, 1), torch.tensor([10.0]), 0.9, 1.0)
    g = 10.0
    for t in reversed(range(T)):
        g = r[t, 0].item() + 0.9 * g
        assert ret[t, 0].item() == pytest.approx(g, rel=1e-6)


# ----------------------------------------------------------------------------- losses


def test_policy_loss_known_values():
    old = torch.zeros(2)
    new = torch.log(torch.tensor([1.5, 0.5]))
    adv = torch.tensor([1.0, -1.0])
    loss, kl, clipfrac = policy_loss(new, old, adv, 0.2)
    # sample 0: max(-1.5, -1.2) = -1.2; sample 1: max(0.5, 0.8) = 0.8
    assert loss.item() == pytest.approx((-1.2 + 0.8) / 2)
    assert clipfrac.item() == 1.0
    assert kl.item() == pytest.approx(((0.5 - math.log(1.5)) + (-0.5 - math.log(0.5))) / 2)


def test_policy_loss_inside_clip_is_plain_surrogate_and_has_gradient():
    new = torch.log(torch.tensor([1.05, 0.97])).requires_grad_()
    adv = torch.tensor([2.0, 1.0])
    loss, _, clipfrac = policy_loss(new, torch.zeros(2), adv, 0.1)
    assert loss.item() == pytest.approx(-(1.05 * 2 + 0.97 * 1) / 2)
    assert clipfrac.item() == 0.0
    loss.backward()
    assert torch.all(new.grad != 0)


def test_advantages_normalised_over_the_batch_or_per_body():
    adv = torch.tensor([1.0, 3.0, 10.0, 30.0, 20.0])
    body = torch.tensor([0, 0, 1, 1, 1])
    whole = normalize_advantages(adv)
    assert torch.equal(whole, (adv - adv.mean()) / (adv.std() + 1e-8))
    per = normalize_advantages(adv, body)
    for b in (0, 1):
        a = per[body == b]
        assert abs(float(a.mean())) < 1e-6 and float(a.std()) == pytest.approx(1.0, abs=1e-6)
    assert torch.allclose(per[:2], torch.tensor([-1.0, 1.0]) / 2 ** 0.5, atol=1e-6)
    assert PPOConfig().adv_norm_scope == "batch"
    with pytest.raises(ValueError, match="adv_norm_scope"):
        PPOConfig(adv_norm_scope="robot")


def test_value_loss_clipped_and_plain():
    new = torch.tensor([1.0, 3.0])
    old = torch.tensor([0.0, 2.9])
    ret = torch.tensor([2.0, 3.0])
    # s0: max((1-2)^2, (0.5-2)^2) = 2.25; s1: max(0, 0) = 0
    assert value_loss(new, old, ret, 0.5, clipped=True).item() == pytest.approx(0.5 * 2.25 / 2)
    assert value_loss(new, old, ret, 0.5, clipped=False).item() == pytest.approx(0.5 * 1.0 / 2)


# ----------------------------------------------------------------------------- normalisers


def test_running_mean_std_merges_batches():
    rng = np.random.default_rng(0)
    x = rng.normal(3.0, 2.0, size=(1000, 4))
    rms = RunningMeanStd(4, epsilon=1e-12)
    for chunk in np.array_split(x, 7):
        rms.update(chunk)
    assert np.allclose(rms.mean, x.mean(0))
    assert np.allclose(rms.var, x.var(0))
    rms.update(np.zeros((0, 4)))  # empty batch: no-op
    assert np.allclose(rms.mean, x.mean(0))


def test_obs_normalizer_counts_only_nonempty_cells_and_keeps_empties_zero():
    rng = np.random.default_rng(1)
    E = 3
    mask = np.zeros((E, 25), dtype=bool)
    mask[:, :10] = True
    mask[1, 10:20] = True
    nodes = np.zeros((E, 25, 8))
    nodes[mask] = rng.normal(5.0, 0.5, size=(mask.sum(), 8))
    glob = rng.normal([1.0, -100.0], [0.1, 10.0], size=(E, 2))
    norm = ObsNormalizer(2)
    norm.update(nodes, glob, mask)
    assert np.allclose(norm.nodes.mean, nodes[mask].mean(0), atol=1e-3)   # zeros of empty cells not counted
    assert np.allclose(norm.globals.mean, glob.mean(0), atol=1e-2)        # per global feature
    n, g = norm.normalize(nodes, glob, mask)
    assert n.dtype == torch.float32 and n.shape == (E, 25, 8) and g.shape == (E, 2)
    assert torch.all(n[torch.from_numpy(~mask)] == 0)
    assert abs(float(n[torch.from_numpy(mask)].mean())) < 1e-3
    # the 8 features share one statistic across cells: cell 0 and cell 5 with equal inputs map equally
    same = nodes.copy()
    same[0, 5] = same[0, 0]
    n2, _ = norm.normalize(same, glob, mask)
    assert torch.equal(n2[0, 5], n2[0, 0])
    # clipping
    far = nodes.copy()
    far[mask] = 1e6
    n3, _ = norm.normalize(far, glob, mask)
    assert float(n3.max()) == pytest.approx(10.0)


def test_obs_normalizer_state_roundtrip_and_global_dim_check():
    norm = ObsNormalizer(3)
    norm.update(np.ones((2, 25, 8)), np.ones((2, 3)) * 4, np.ones((2, 25), dtype=bool))
    other = ObsNormalizer(3)
    other.load_state_dict(norm.state_dict())
    assert np.array_equal(other.globals.mean, norm.globals.mean) and other.nodes.count == norm.nodes.count
    with pytest.raises(ValueError, match="global features"):
        ObsNormalizer(2).load_state_dict(norm.state_dict())


def test_reward_scaler_is_per_body():
    body_index = np.array([0, 0, 1, 1])
    sc = RewardScaler(body_index, 2, gamma=0.99)
    rng = np.random.default_rng(0)
    outs = []
    for _ in range(300):
        r = np.concatenate([rng.normal(1.0, 0.1, 2), rng.normal(100.0, 10.0, 2)])
        outs.append(sc(r, np.zeros(4, dtype=bool)))
    late = np.abs(np.array(outs[-50:]))
    # both bodies end up on the same scale although their raw rewards differ 100x
    assert 0.2 < late[:, :2].mean() / late[:, 2:].mean() < 5
    assert sc.rms[1].var > 100 * sc.rms[0].var
    # returns reset where done
    sc(np.ones(4), np.array([True, False, True, False]))
    assert sc.returns[0] == 0 and sc.returns[2] == 0 and sc.returns[1] != 0


def test_reward_scaler_hand_case_and_clip():
    sc = RewardScaler(np.array([0, 0]), 1, gamma=0.5, eps=0.0)
    out = sc(np.array([1.0, 3.0]), np.array([False, False]))
    # returns = [1, 3] (batch mean 2, var 1, count 2) merged into the prior (mean 0, var 1, count 1e-4)
    tot = 1e-4 + 2
    var = (1.0 * 1e-4 + 1.0 * 2 + 2.0 ** 2 * 1e-4 * 2 / tot) / tot
    assert np.allclose(out, np.array([1.0, 3.0]) / math.sqrt(var))
    out2 = sc(np.array([0.0, 0.0]), np.array([False, False]))  # returns now [0.5, 1.5]
    assert np.all(out2 == 0)
    assert np.allclose(sc.returns, [0.5, 1.5])
    big = RewardScaler(np.array([0]), 1, gamma=0.5, clip=10.0)
    big.rms[0].var = np.array(1e-6)
    assert big(np.array([5.0]), np.array([False]))[0] <= 10.0


def test_reward_scaler_disabled_passes_rewards_through():
    sc = RewardScaler(np.array([0, 1]), 2, gamma=0.9, enabled=False)
    r = np.array([3.0, -4.0])
    assert np.array_equal(sc(r, np.zeros(2, dtype=bool)), r)


# ----------------------------------------------------------------------------- config


def test_profiles_and_validation():
    assert set(PROFILES) == {"smoke", "quick", "cpu", "paper"}
    p = get_profile("paper")
    assert (p.n_train_bodies, p.ppo.n_envs, p.ppo.n_steps, p.ppo.n_epochs, p.ppo.minibatch_size) == (15, 16, 128, 4, 170)
    assert (p.ppo.lr, p.ppo.clip_coef, p.iterations, p.eval_interval, len(p.seeds), p.finetune_iterations) == \
        (1e-4, 0.1, 1000, 50, 5, 500)
    assert p.ppo.adam_eps == 1e-5 and p.ppo.gamma == 0.99 and p.ppo.gae_lambda == 0.95
    assert p.ppo.max_grad_norm == 0.5 and p.ppo.vf_coef == 0.5 and p.ppo.clip_value_loss
    with pytest.raises(ValueError, match="unknown profile"):
        get_profile("fast")
    with pytest.raises(ValueError, match="n_envs"):
        PPOConfig(n_envs=0)
    d = p.to_dict()
    assert d["ppo"]["minibatch_size"] == 170 and d["name"] == "paper"


def test_threads_from_env(monkeypatch):
    monkeypatch.setenv("HMLIB_THREADS", "3")
    assert threads_from_env() == 3
    monkeypatch.setenv("HMLIB_THREADS", "0")
    with pytest.raises(ValueError):
        threads_from_env()
    monkeypatch.delenv("HMLIB_THREADS")
    assert threads_from_env(2) == 2


def test_obs_normalizer_cell_mode_removes_each_slot_offset():
    rng = np.random.default_rng(2)
    E = 50
    mask = np.ones((E, 25), dtype=bool)
    mask[:, 24] = False
    offset = np.linspace(-1, 1, 25)[None, :, None]                      # static position of each cell
    nodes = (offset + 0.01 * rng.normal(size=(E, 25, 8))) * mask[..., None]
    glob = rng.normal(size=(E, 2))
    kind, cell = ObsNormalizer(2), ObsNormalizer(2, node_stats="cell")
    for norm in (kind, cell):
        norm.update(nodes, glob, mask)
    nk, _ = kind.normalize(nodes, glob, mask)
    nc, _ = cell.normalize(nodes, glob, mask)
    # kind: one statistic, so the per-cell offsets dominate; cell: each slot ~ N(0, 1)
    assert float(nk[:, :24].std(dim=0).mean()) < 0.1
    assert float(nc[:, :24].std(dim=0).mean()) == pytest.approx(1.0, abs=0.1)
    assert torch.all(nc[:, 24] == 0)
    other = ObsNormalizer(2)
    other.load_state_dict(cell.state_dict())
    assert torch.equal(other.normalize(nodes, glob, mask)[0], nc)
    with pytest.raises(ValueError, match="node_stats"):
        ObsNormalizer(2, node_stats="bodies")
    with pytest.raises(ValueError, match="n_bodies"):
        ObsNormalizer(2, node_stats="body")


def test_cpu_is_the_papers_iteration_and_quick_the_former_cpu():
    cpu, paper, quick = get_profile("cpu"), get_profile("paper"), get_profile("quick")
    assert cpu.ppo == paper.ppo                                   # every PPO setting as the paper
    assert (cpu.ppo.n_envs, cpu.ppo.n_steps, cpu.ppo.n_epochs, cpu.ppo.minibatch_size, cpu.ppo.lr,
            cpu.ppo.clip_coef) == (16, 128, 4, 170, 1e-4, 0.1)
    assert (cpu.n_train_bodies, cpu.n_unseen_bodies, cpu.iterations, cpu.eval_interval,
            cpu.finetune_iterations, cpu.seeds) == (15, 10, 100, 10, 50, (0,))
    q = quick.ppo                                                 # the reduced settings of the old cpu
    assert (q.n_envs, q.n_steps, q.n_epochs, q.minibatch_size, q.lr, q.clip_coef) == (2, 128, 2, 256, 3e-4, 0.2)
    assert (quick.iterations, quick.eval_interval, quick.finetune_iterations, quick.seeds,
            quick.catcher_eval_episodes) == (70, 10, 35, (0,), 2)
    assert cpu.ppo.node_stats == paper.ppo.node_stats == "body"   # per-body statistics (docs/fidelity.md)
    assert quick.ppo.node_stats == get_profile("smoke").ppo.node_stats == "kind"   # the reduced ones: shared


def test_ppo_overrides_parse_by_type_and_name_the_profile():
    o = parse_overrides(["node_stats=kind", "lr=3e-4", "norm_reward=false", "target_kl=None", "n_epochs=2"])
    assert o == {"node_stats": "kind", "lr": 3e-4, "norm_reward": False, "target_kl": None, "n_epochs": 2}
    assert isinstance(o["lr"], float) and isinstance(o["n_epochs"], int)
    p = profile_with_overrides("cpu", o)
    assert p.name == "cpu+lr=0.0003+n_epochs=2+node_stats=kind+norm_reward=False"
    assert (p.ppo.node_stats, p.ppo.lr, p.ppo.norm_reward, p.ppo.n_epochs) == ("kind", 3e-4, False, 2)
    assert p.iterations == 100 and p.ppo.n_envs == 16             # the rest is cpu's
    assert get_profile(p.name) == p                               # the name alone identifies the run
    assert get_profile("cpu+lr=3e-4").name == "cpu+lr=0.0003"     # canonical spelling
    assert profile_with_overrides("cpu", {"lr": 1e-4}).name == "cpu"  # equal to the base: no suffix
    for name in ("bootstrap_truncation", "norm_reward", "eval_select", "eval_stochastic", "node_stats"):
        assert name in PPOConfig.__dataclass_fields__             # each ablation is one flag
    with pytest.raises(ValueError, match=r"unknown PPOConfig field 'lrate'.*fields: n_envs, n_steps"):
        parse_overrides(["lrate=1"])
    with pytest.raises(ValueError, match="takes a float"):
        parse_overrides(["lr=fast"])
    with pytest.raises(ValueError, match="takes a bool"):
        parse_overrides(["norm_reward=maybe"])
    with pytest.raises(ValueError, match="field=value"):
        parse_overrides(["node_stats"])
    with pytest.raises(ValueError, match="node_stats must be one of kind, cell, body"):
        get_profile("cpu+node_stats=robot")
    with pytest.raises(ValueError, match="needs eval_stochastic"):
        get_profile("cpu+eval_select=stochastic+eval_stochastic=False")


def test_overrides_reach_the_body_counts_and_the_network():
    o = parse_overrides(["n_train_bodies=12", "model.pos_std=1.0", "model.per_head_messages=true"])
    assert o == {"n_train_bodies": 12, "model.pos_std": 1.0, "model.per_head_messages": True}
    p = profile_with_overrides("cpu", o)
    assert p.name == "cpu+model.per_head_messages=True+model.pos_std=1.0+n_train_bodies=12"
    assert (p.n_train_bodies, p.n_unseen_bodies, p.model_overrides) == (12, 10, {"pos_std": 1.0,
                                                                               "per_head_messages": True})
    assert p.ppo == get_profile("cpu").ppo and get_profile(p.name) == p
    assert profile_with_overrides("cpu", {"n_train_bodies": 15}).name == "cpu"          # the base's own value
    q = profile_with_overrides("cpu+n_train_bodies=12", {"lr": 3e-4})                   # overrides accumulate
    assert q.name == "cpu+lr=0.0003+n_train_bodies=12" and q.n_train_bodies == 12
    longer = get_profile("cpu+finetune_iterations=100")                                # the fine-tuning's length
    assert (longer.finetune_iterations, longer.iterations, longer.ppo) == (100, 100, get_profile("cpu").ppo)
    with pytest.raises(ValueError, match="finetune_iterations must be >= 1"):
        parse_overrides(["finetune_iterations=0"])
    with pytest.raises(ValueError, match="n_train_bodies must be >= 1"):
        parse_overrides(["n_train_bodies=0"])
    with pytest.raises(ValueError, match="Profile.n_train_bodies takes a int"):
        parse_overrides(["n_train_bodies=many"])
    with pytest.raises(ValueError, match="model option 'model.x'"):
        parse_overrides(["model.x=a/b"])
    from hmlib.models import build

    with pytest.raises(ValueError, match=r"unknown option\(s\) \['bogus'\] for hm-d"):
        build("hm-d", 2, **get_profile("cpu+model.bogus=1").model_overrides)


def test_a_profiles_per_method_model_defaults_reach_that_methods_runs_only():
    import dataclasses

    from hmlib.experiments.identity import RunIdentity, config_differences

    base = get_profile("smoke")
    prof = dataclasses.replace(base, method_model_defaults={"metamorph": {"pos_std": 1.0, "n_layers": 2}})
    mm, hm = prof.for_method("metamorph"), prof.for_method("hm-d")
    assert mm.model_overrides == {"pos_std": 1.0, "n_layers": 2} and mm.method_model_defaults == {}
    assert hm.model_overrides == {} and hm.to_dict() == base.to_dict() and mm.for_method("metamorph") == mm
    mine = profile_with_overrides(prof, {"model.pos_std": 0.5}).for_method("metamorph")
    assert mine.model_overrides == {"pos_std": 0.5, "n_layers": 2}          # a --set beats the method's entry
    bodies = [np.ones((5, 5), dtype=np.int64)]
    ids = {m: RunIdentity.of("train", "Walker-v0", m, 0, prof, bodies, "paper").config for m in ("metamorph", "hm-d")}
    assert ids["metamorph"]["model_overrides"] == {"pos_std": 1.0, "n_layers": 2}
    assert ids["hm-d"]["model_overrides"] == {}
    # a checkpoint made before the entry existed differs in exactly those options for metamorph
    before = RunIdentity.of("train", "Walker-v0", "metamorph", 0, base, bodies, "paper").config
    assert config_differences(before, ids["metamorph"], "metamorph") == ["model_overrides.n_layers",
                                                                         "model_overrides.pos_std"]
    # an option named at the network's own default is the same configuration as leaving it out
    named = profile_with_overrides(base, {"model.pos_std": 0.02, "model.n_layers": 5})
    same = {**RunIdentity.of("train", "Walker-v0", "metamorph", 0, named, bodies, "paper").config,
            "name": before["name"]}
    assert config_differences(before, same, "metamorph") == []
    assert config_differences(before, same) == ["model_overrides.n_layers", "model_overrides.pos_std"]
    assert config_differences(before, same, "amorpheus") == ["model_overrides.n_layers"]   # 3 layers there


@pytest.mark.parametrize("name", ["cpu", "paper"])
def test_the_paper_protocol_builds_metamorph_as_the_papers_code_and_leaves_the_others(name):
    """``cpu`` and ``paper`` give MetaMorph the paper's code's init (std-1 position embedding,
    PyTorch's embedding bias, blocks copied from one) and keep its mask; no other method changes,
    and the reduced profiles keep ours; the run made before is named by reverting all three."""
    from hmlib.models import build

    prof = get_profile(name)
    mm = prof.for_method("metamorph").model_overrides
    assert mm == {"pos_std": 1.0, "embed_bias": "default", "identical_layers": True}
    assert all(prof.for_method(m).model_overrides == {} for m in ("hm-d", "hm-n", "amorpheus"))
    assert all(get_profile(p).for_method("metamorph").model_overrides == {} for p in ("smoke", "quick"))
    torch.manual_seed(0)
    net = build("metamorph", 2, **mm).actor
    assert net.pos.std().item() == pytest.approx(1.0, rel=0.1) and torch.count_nonzero(net.embed.bias) == 128
    first = net.layers[0].state_dict()
    assert all(torch.equal(first[k], v) for blk in net.layers[1:] for k, v in blk.state_dict().items())
    assert net.mask_empty
    before = get_profile(f"{name}+model.embed_bias=zero+model.identical_layers=False+model.pos_std=0.02")
    assert before.for_method("metamorph").model_overrides == {"pos_std": 0.02, "embed_bias": "zero",
                                                              "identical_layers": False}


def _body_case(seed: int = 3):
    """3 envs of 2 bodies (env 2 runs body 0 again), different offsets per body and cell."""
    rng = np.random.default_rng(seed)
    masks = np.ones((2, 25), dtype=bool)
    masks[1, 20:] = False
    body_index = np.array([0, 1, 0])
    mask = masks[body_index]
    offset = np.stack([np.linspace(-1, 1, 25), np.linspace(3, 5, 25)])[:, :, None]   # [2 bodies, 25, 1]
    nodes = (offset[body_index][None] + 0.1 * rng.normal(size=(200, 3, 25, 8))) * mask[None, ..., None]
    glob = np.array([[0.0, 10.0], [5.0, -10.0], [0.0, 10.0]])[None] + rng.normal(size=(200, 3, 2))
    return body_index, mask, nodes, glob


def test_obs_normalizer_body_mode_keeps_statistics_per_body():
    body_index, mask, nodes, glob = _body_case()
    norm = ObsNormalizer(2, node_stats="body", n_bodies=2)
    for t in range(200):
        norm.update(nodes[t], glob[t], mask, body_index)
    assert norm.n_bodies == 2 and norm.body_nodes[0].mean.shape == (25, 8)
    # body 0's statistics are those of envs 0 and 2 only, per (cell, feature); globals per body
    assert np.allclose(norm.body_nodes[0].mean, nodes[:, [0, 2]].reshape(-1, 25, 8).mean(0), atol=1e-3)
    assert np.allclose(norm.body_globals[1].mean, glob[:, 1].mean(0), atol=1e-3)
    n, g = norm.normalize(nodes[-1], glob[-1], mask, body_index)
    assert torch.all(n[torch.from_numpy(~mask)] == 0)
    out = np.stack([norm.normalize(nodes[t], glob[t], mask, body_index)[0].numpy() for t in range(200)])
    for envs in ([0, 2], [1]):                                    # each body, each live slot ~ N(0, 1)
        x = out[:, envs].reshape(-1, 25, 8)
        live = mask[envs[0]]
        assert np.abs(x[:, live].mean(0)).max() < 0.05 and np.allclose(x[:, live].std(0), 1.0, atol=0.05)
    kind = ObsNormalizer(2)                                       # one statistic cannot remove the offsets
    for t in range(200):
        kind.update(nodes[t], glob[t], mask)
    nk = kind.normalize(nodes[-1], glob[-1], mask)[0]
    assert abs(float(nk[1][torch.from_numpy(mask[1])].mean())) > 0.5
    # the same input normalises differently for the two bodies, equally for the same body
    same_n, same_g = np.repeat(nodes[-1][:1], 3, axis=0), np.repeat(glob[-1][:1], 3, axis=0)
    ns, _ = norm.normalize(same_n, same_g, np.ones((3, 25), dtype=bool), body_index)
    assert torch.equal(ns[0], ns[2]) and not torch.equal(ns[0], ns[1])
    other = ObsNormalizer(2)                                      # state round trip
    other.load_state_dict(norm.state_dict())
    assert other.n_bodies == 2 and torch.equal(other.normalize(nodes[0], glob[0], mask, body_index)[0],
                                               norm.normalize(nodes[0], glob[0], mask, body_index)[0])
    with pytest.raises(ValueError, match="needs body_index"):
        norm.normalize(nodes[0], glob[0], mask)
    with pytest.raises(ValueError, match=r"body_index must hold 3 indices in 0..1"):
        norm.update(nodes[0], glob[0], mask, np.array([0, 1, 2]))
    fresh = norm.for_new_bodies(4)
    assert fresh.n_bodies == 4 and fresh.body_nodes[0].count < 1 and fresh.clip == norm.clip
    assert norm.nodes.count < 1                                    # body mode keeps only per-body statistics


# ----------------------------------------------------------------------------- empty-cell inputs

EMPTY_BODIES = [np.array([[0, 0, 0, 0, 0], [0, 1, 4, 0, 0], [0, 2, 3, 2, 0], [0, 1, 0, 1, 0], [0, 1, 0, 1, 0]]),
                np.array([[0, 0, 0, 0, 0], [0, 0, 0, 0, 0], [3, 3, 3, 3, 3], [3, 0, 0, 0, 3], [3, 0, 0, 0, 3]])]


def _paper_case(seed: int = 4):
    """3 envs (bodies 0, 1, 0) of hand-made node features (0 at empty cells, as the env gives them),
    globals and absolute COMs: (body_index [3], mask [3, 25], nodes [3, 25, 8], glob [3, 2], com [3, 2])."""
    rng = np.random.default_rng(seed)
    body_index = np.array([0, 1, 0])
    mask = np.stack([b.reshape(-1) != 0 for b in EMPTY_BODIES])[body_index]
    nodes = rng.normal(0.0, 0.1, (3, 25, 8)) * mask[..., None]
    return body_index, mask, nodes, rng.normal(size=(3, 2)), rng.uniform(0.5, 3.0, (3, 2))


def test_empty_inputs_paper_gives_empty_cells_minus_the_com_of_a_real_step():
    from hmlib.ppo import cell_masks
    from hmlib.sim import VecEnv

    env = VecEnv("Walker-v0", EMPTY_BODIES, threads=1)
    env.reset()
    rng = np.random.default_rng(0)
    for _ in range(3):
        obs, *_ = env.step(rng.uniform(-0.4, 0.6, size=(2, 25)))
    mask = cell_masks(EMPTY_BODIES)
    raw = obs.nodes.copy()
    x = ObsNormalizer(2, empty_inputs="paper").inputs(obs.nodes, mask, obs.com)
    assert x.shape == (2, 25, 8) and np.array_equal(obs.nodes, raw)          # the env's observation untouched
    for e in range(2):
        com = env.object_positions("robot", e).mean(axis=1)                   # [2]: from the robot's points
        want = np.repeat(-com, 4)                                             # -x four times, then -y
        np.testing.assert_allclose(x[e, ~mask[e]], np.broadcast_to(want, ((~mask[e]).sum(), 8)), rtol=0, atol=1e-14)
        assert np.array_equal(x[e, mask[e]], obs.nodes[e, mask[e]])           # voxels: relative corners as before
        assert np.abs(com).min() > 0.1
    assert ObsNormalizer(2).inputs(obs.nodes, mask, obs.com) is obs.nodes    # "zero": the env's own
    with pytest.raises(ValueError, match="needs the robots' COM"):
        ObsNormalizer(2, empty_inputs="paper").inputs(obs.nodes, mask)
    with pytest.raises(ValueError, match=r"com must have shape \(2, 2\)"):
        ObsNormalizer(2, empty_inputs="paper").inputs(obs.nodes, mask, obs.com[:1])
    env.close()


def test_empty_inputs_paper_counts_and_normalises_every_cell():
    body_index, mask, nodes, glob, com = _paper_case()
    empty = np.repeat(-com, 4, axis=1)[:, None, :]                            # [3, 1, 8]
    inputs = np.where(mask[..., None], nodes, empty)
    zero, paper = ObsNormalizer(2), ObsNormalizer(2, empty_inputs="paper")
    zero.update(nodes, glob, mask, com=com)
    paper.update(nodes, glob, mask, com=com)
    assert zero.nodes.count == pytest.approx(mask.sum() + 1e-4)
    assert paper.nodes.count == pytest.approx(3 * 25 + 1e-4)                  # empty cells counted too
    assert np.allclose(paper.nodes.mean, inputs.reshape(-1, 8).mean(0), atol=1e-5)
    n, _ = paper.normalize(nodes, glob, mask, com=com)
    want = np.clip((inputs - paper.nodes.mean) / np.sqrt(paper.nodes.var + paper.eps), -10, 10)
    assert np.array_equal(n.numpy(), want.astype(np.float32))
    assert torch.all(n[torch.from_numpy(~mask)] != 0)                        # empty cells: normalised -COM
    assert torch.all(zero.normalize(nodes, glob, mask, com=com)[0][torch.from_numpy(~mask)] == 0)
    cell = ObsNormalizer(2, node_stats="cell", empty_inputs="paper")         # per slot: every env counts
    cell.update(nodes, glob, mask, com=com)
    assert all(r.count == pytest.approx(3 + 1e-4) for r in cell.cells)
    body = ObsNormalizer(2, node_stats="body", n_bodies=2, empty_inputs="paper")
    body.update(nodes, glob, mask, body_index, com=com)
    slot = int(np.flatnonzero(~mask[0])[0])
    assert np.allclose(body.body_nodes[0].mean[slot], inputs[[0, 2], slot].mean(0), rtol=1e-3)  # -COM of envs 0, 2
    assert torch.all(body.normalize(nodes, glob, mask, body_index, com=com)[0][torch.from_numpy(~mask)] != 0)
    raw, _ = ObsNormalizer(2, enabled=False, empty_inputs="paper").normalize(nodes, glob, mask, com=com)
    assert np.array_equal(raw.numpy(), inputs.astype(np.float32))          # no normalisation: the raw inputs
    with pytest.raises(ValueError, match="needs the robots' COM"):
        paper.update(nodes, glob, mask)
    other = ObsNormalizer(2)                                                 # the state carries the choice
    other.load_state_dict(paper.state_dict())
    assert other.empty_inputs == "paper"
    assert torch.equal(other.normalize(nodes, glob, mask, com=com)[0], n)
    assert paper.for_new_bodies(1).empty_inputs == "paper" and body.for_new_bodies(3).empty_inputs == "paper"
    old = {k: v for k, v in paper.state_dict().items() if k != "empty_inputs"}  # a state from before the option
    other.load_state_dict(old)
    assert other.empty_inputs == "zero"


def test_empty_inputs_default_is_zero_and_leaves_the_normaliser_as_it_was():
    assert PPOConfig().empty_inputs == "zero"
    assert all(p.ppo.empty_inputs == "zero" for p in PROFILES.values())
    body_index, mask, nodes, glob, com = _paper_case()
    a, b = ObsNormalizer(2), ObsNormalizer(2, node_stats="body", n_bodies=2)
    a.update(nodes, glob, mask)
    b.update(nodes, glob, mask, body_index)
    a2, b2 = ObsNormalizer(2, empty_inputs="zero"), ObsNormalizer(2, node_stats="body", n_bodies=2)
    a2.update(nodes, glob, mask, com=com)                                    # a COM given changes nothing
    b2.update(nodes, glob, mask, body_index, com=com)
    assert np.array_equal(a.nodes.mean, a2.nodes.mean) and np.array_equal(a.nodes.var, a2.nodes.var)
    assert np.array_equal(b.body_nodes[1].mean, b2.body_nodes[1].mean)
    for x, y, bi in ((a, a2, None), (b, b2, body_index)):
        n, g = x.normalize(nodes, glob, mask, bi)
        n2, g2 = y.normalize(nodes, glob, mask, bi, com=com)
        assert torch.equal(n, n2) and torch.equal(g, g2) and torch.all(n[torch.from_numpy(~mask)] == 0)
    assert a.state_dict()["empty_inputs"] == "zero"


def test_empty_inputs_choices_override_and_label():
    from hmlib.experiments.identity import _added_at_default
    from hmlib.labels import profile_label

    with pytest.raises(ValueError, match=r"PPOConfig.empty_inputs must be one of zero, paper, got 'com'"):
        PPOConfig(empty_inputs="com")
    with pytest.raises(ValueError, match=r"empty_inputs must be one of zero, paper, got 'minus'"):
        ObsNormalizer(2, empty_inputs="minus")
    state = ObsNormalizer(2).state_dict()
    with pytest.raises(ValueError, match="empty_inputs must be one of zero, paper"):
        ObsNormalizer(2).load_state_dict({**state, "empty_inputs": "bogus"})
    with pytest.raises(ValueError, match="empty_inputs must be one of zero, paper"):
        get_profile("cpu+empty_inputs=bogus")
    prof = get_profile("cpu+empty_inputs=paper")
    assert prof.ppo.empty_inputs == "paper" and prof.ppo.node_stats == "body"
    assert profile_with_overrides("cpu", parse_overrides(["empty_inputs=paper"])).name == "cpu+empty_inputs=paper"
    assert profile_with_overrides("cpu", {"empty_inputs": "zero"}).name == "cpu"  # the default: no suffix
    assert profile_label("cpu+empty_inputs=paper") == "cpu, empty cells carry -COM (the paper's inputs)"
    # a checkpoint from before the field belongs to a run that leaves it at its default, not to "paper"
    old = {"ppo.lr": 1e-4}
    assert _added_at_default("ppo.empty_inputs", old, {"ppo.lr": 1e-4, "ppo.empty_inputs": "zero"})
    assert not _added_at_default("ppo.empty_inputs", old, {"ppo.lr": 1e-4, "ppo.empty_inputs": "paper"})


def test_trainer_and_evaluator_give_empty_cells_the_normalised_com():
    from hmlib.models import build
    from hmlib.ppo import Evaluator, PPOTrainer, cell_masks
    from hmlib.sim import VecEnv

    torch.manual_seed(0)
    env = VecEnv("Walker-v0", EMPTY_BODIES, threads=1)
    model = build("metamorph", 2, mask_empty=False)
    cfg = PPOConfig(n_envs=1, n_steps=3, n_epochs=1, minibatch_size=6, empty_inputs="paper")
    trainer = PPOTrainer(env, model, EMPTY_BODIES, cfg)
    assert trainer.obs_norm.empty_inputs == "paper"
    trainer.reset_envs(0)
    ro = trainer.collect()
    assert trainer.obs_norm.nodes.count == pytest.approx(3 * 2 * 25 + 1e-4)
    empty = torch.from_numpy(~cell_masks(EMPTY_BODIES))
    for t in range(3):
        for e in range(2):
            x = ro.nodes[t, e][empty[e]]                                     # [n_empty, 8]
            assert torch.all(x != 0) and torch.all(x == x[0])                # one normalised -COM per env
    returns = Evaluator(env, EMPTY_BODIES, max_steps=2).evaluate(model, trainer.obs_norm)
    assert returns.shape == (2, 1) and np.isfinite(returns).all()
    with pytest.raises(ValueError, match="empty_inputs='zero'"):
        PPOTrainer(env, model, EMPTY_BODIES, PPOConfig(n_envs=1, n_steps=3), obs_norm=trainer.obs_norm)
    env.close()


class _ScriptedEnv:
    """Four envs, bodies 0, 1, 0, 1 (two episodes each); reward e + 1 per step; env 3 terminates
    at its step 2, the others run to the time limit of 4 steps."""
    body_index = np.array([0, 1, 0, 1])
    num_envs = 4
    max_episode_steps = 4

    def reset(self, seed=None, **options):
        self.t, self.seen = 0, []
        return "obs0"

    def step(self, actions):
        assert actions.shape == (4, 25)
        self.seen.append(actions[:, 0].copy())
        self.t += 1
        terminated = np.array([False, False, False, self.t == 2])
        truncated = np.full(4, self.t >= self.max_episode_steps) & ~terminated
        return f"obs{self.t}", np.arange(1.0, 5.0), terminated, truncated, {}


def test_evaluator_play_runs_any_action_function_per_body_and_episode():
    from hmlib.ppo import Evaluator

    env = _ScriptedEnv()
    ev = Evaluator(env, EMPTY_BODIES, episodes=2)
    obs_seen = []

    def act(obs):
        obs_seen.append(obs)
        return np.full((4, 25), float(len(obs_seen)))

    returns = ev.play(act)                                             # [n_bodies, episodes]
    assert obs_seen == ["obs0", "obs1", "obs2", "obs3"]                # each step's action sees the last obs
    np.testing.assert_array_equal(env.seen[-1], np.full(4, 4.0))
    np.testing.assert_array_equal(returns, [[1 * 4, 3 * 4], [2 * 4, 4 * 2]])
    np.testing.assert_array_equal(ev.episode_lengths, [[4, 4], [4, 2]])
    np.testing.assert_array_equal(ev.terminated, [[False, False], [False, True]])

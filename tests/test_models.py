"""The controllers: locality of message passing, type-specific weights, masks, batching, registry."""
import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from hmlib import morphology as M
from hmlib.models import METHODS, build, relation_layout
from hmlib.models.common import TypedLinear, split_sorted
from hmlib.models.graph import TypeGroups

torch.set_num_threads(1)
HM = ("hm-d", "hm-n", "hm-nd")


def _bodies():
    a = np.array([[0, 3, 0, 0, 0],
                  [1, 2, 4, 0, 0],
                  [0, 2, 0, 0, 0],
                  [0, 3, 3, 1, 0],
                  [0, 0, 0, 4, 0]])
    b = np.array([[4, 4, 4, 4, 4],
                  [2, 0, 0, 0, 1],
                  [2, 0, 3, 0, 1],
                  [2, 2, 3, 1, 1],
                  [0, 0, 0, 0, 0]])
    c = np.full((5, 5), 3)
    c[0, 0], c[4, 4], c[2, 2] = 0, 1, 2
    chain = np.zeros((5, 5), int)
    chain[2] = [3, 1, 2, 2, 4]
    return [a, b, c, chain]


def _inputs(n, g_dim=2, seed=0):
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n, 25, 8, generator=gen), torch.randn(n, g_dim, generator=gen)


def _model(method, seed=0, **kw):
    torch.manual_seed(seed)
    return build(method, 2, **kw).double()


def _jacobian_support(net, nodes, globals_, graph):
    """[25, 25] bool: output of cell t depends on the features of cell s (sample 0)."""
    nodes = nodes[:1].clone().requires_grad_(True)
    out, _ = net(nodes, globals_[:1], graph[:1])
    sup = np.zeros((25, 25), bool)
    for t in range(25):
        (gr,) = torch.autograd.grad(out[0, t], nodes, retain_graph=True)
        sup[t] = (gr[0].abs().sum(-1) > 0).numpy()
    return sup


@pytest.mark.parametrize("method", HM)
@pytest.mark.parametrize("layers", [1, 2, 3])
def test_output_depends_only_on_cells_within_L_hops(method, layers):
    ac = _model(method, n_layers=layers)
    bodies = _bodies()
    for bi in (0, 1, 3):
        graph = ac.graphs([bodies[bi]])
        nodes, glob = _inputs(1)
        sup = _jacobian_support(ac.actor, nodes.double(), glob.double(), graph)
        dist = M.hop_distances(M.body_graph(bodies[bi]))
        allowed = dist <= layers
        tgt = M.body_graph(bodies[bi]).targets
        assert not (sup & ~allowed).any(), f"body {bi}: dependence beyond {layers} hops"
        # and the dependence is really there for every updated cell (cannot pass by accident)
        assert (sup[tgt] == allowed[tgt]).all()
        # empty cells are never updated: they depend on their own features only
        for t in np.nonzero(~tgt)[0]:
            assert sup[t].sum() == 1 and sup[t, t]


def test_one_layer_target_hears_exactly_its_4_neighbours():
    ac = _model("hm-d", n_layers=1)
    body = _bodies()[0]
    graph = ac.graphs([body])
    nodes, glob = _inputs(1)
    sup = _jacobian_support(ac.actor, nodes.double(), glob.double(), graph)
    g = M.body_graph(body)
    expect = g.adj | np.eye(25, dtype=bool)
    assert (sup[g.targets] == expect[g.targets]).all()
    assert not sup[6, 0]           # diagonal cell is not heard


def test_eight_neighbourhood_hears_diagonals():
    ac = _model("hm-d", n_layers=1, neighbourhood=8)
    body = _bodies()[0]
    sup = _jacobian_support(ac.actor, *[t.double() for t in _inputs(1)], ac.graphs([body]))
    assert sup[6, 0] and sup[6, 12]


def _reference_layer(layer, x, body, kind, convention="empty-source", neighbourhood=4):
    """Slow per-node HGT layer from the formula and morphology's global edge tables. x: [25, d]."""
    g = M.body_graph(body, neighbourhood, convention)
    table = g.edges(kind)
    h, dk = layer.h, layer.dk
    out = x.clone()
    for t in range(25):
        if not g.targets[t]:
            continue
        tt = int(g.types[t])
        w, b = layer.q.weight[layer.q.row[tt]], layer.q.bias[layer.q.row[tt]]
        q = (x[t] @ w + b).view(h, dk)
        srcs = np.nonzero(g.adj[t])[0]
        if len(srcs) == 0:
            continue
        ks, ms = [], []
        for s in srcs:
            ts = int(g.types[s])
            kv = x[s] @ layer.kv.weight[layer.kv.row[ts]] + layer.kv.bias[layer.kv.row[ts]]
            k, v = kv[:layer.d].view(h, dk), kv[layer.d:].view(h, dk)
            e = layer.msg[int(table[t, s])]       # [he, dk, dk]
            ks.append(k)
            ms.append(torch.stack([v[i] @ e[min(i, e.shape[0] - 1)] for i in range(h)]))
        ks, ms = torch.stack(ks), torch.stack(ms)   # [n, h, dk]
        alpha = torch.softmax((ks * q).sum(-1) / math.sqrt(dk), 0)  # [n, h]
        agg = (alpha.unsqueeze(-1) * ms).sum(0).reshape(-1)
        ra = layer.out.row[tt]
        out[t] = x[t] + F.gelu(agg) @ layer.out.weight[ra] + layer.out.bias[ra]
    return out


@pytest.mark.parametrize("method,conv,per_head,nb", [
    ("hm-d", "empty-source", False, 4), ("hm-n", "empty-source", False, 4), ("hm-nd", "empty-source", True, 4),
    ("hm-d", "empty-target", True, 4), ("hm-n", "empty-target", False, 4), ("hm-nd", "empty-target", False, 4),
    ("hm-d", "empty-source", False, 8), ("hm-nd", "empty-source", False, 8), ("hm-n", "empty-target", True, 8)])
def test_batched_layer_equals_per_node_reference(method, conv, per_head, nb):
    ac = _model(method, convention=conv, per_head_messages=per_head, neighbourhood=nb)
    layer = ac.actor.layers[0]
    bodies = _bodies()
    graph = ac.graphs(bodies)
    x = torch.randn(len(bodies), 25, 128, dtype=torch.float64)
    y, attn = layer(x, graph, return_attn=True)
    kind = {"hm-d": "d", "hm-n": "n", "hm-nd": "nd"}[method]
    for i, body in enumerate(bodies):
        ref = _reference_layer(layer, x[i], body, kind, conv, nb)
        assert torch.allclose(y[i], ref, atol=1e-10), f"body {i}"
    # attention: rows of cells with neighbours sum to 1, zero off the neighbourhood
    adj = graph.adj.unsqueeze(1)
    assert (attn[~adj.expand_as(attn)] == 0).all()
    has = graph.adj.any(-1).unsqueeze(1).expand(-1, attn.shape[1], -1)
    assert torch.allclose(attn.sum(-1)[has], torch.ones(()).double())


@pytest.mark.parametrize("method", ["hm-d", "hm-n", "hm-nd"])
@pytest.mark.parametrize("dtype", [torch.float64, torch.bfloat16])
def test_sorted_residual_stream_equals_cell_order_layers(method, dtype):
    """encode() keeps the residual stream type-sorted (padded in bf16); the result equals the
    layers applied one by one in cell order, bit for bit."""
    ac = _model(method)
    net = ac.actor.double() if dtype == torch.float64 else ac.actor
    bodies = _bodies()
    graph = ac.graphs(bodies)
    nodes = torch.randn(len(bodies), 25, 8, dtype=torch.float64).to(dtype)
    got, _, states = net.encode(nodes, graph, return_states=True)
    groups = graph.type_groups(1)
    x = net.encoder.sorted_forward(split_sorted(nodes.reshape(-1, 8), groups))
    x = torch.tanh(x).index_select(0, groups.inv).view(len(bodies), 25, -1) + net.pos.to(dtype)
    want = [x]
    for layer in net.layers:
        x, _ = layer(x, graph)
        want.append(x)
    assert all(torch.equal(a, b) for a, b in zip(states, want))
    assert torch.equal(got, net.norm(x))


@pytest.mark.parametrize("method", METHODS)
def test_mixed_batch_equals_each_body_alone(method):
    ac = _model(method)
    bodies = _bodies()
    graphs = ac.graphs(bodies)
    ids = np.array([2, 0, 3, 1, 0, 2])
    nodes, glob = _inputs(len(ids))
    nodes, glob = nodes.double(), glob.double()
    a, lp, v = ac.act(nodes, glob, graphs[ids], deterministic=True)
    for row, bid in enumerate(ids):
        a1, lp1, v1 = ac.act(nodes[row:row + 1], glob[row:row + 1], graphs[[bid]], deterministic=True)
        assert torch.allclose(a[row], a1[0], atol=1e-10)
        assert torch.allclose(lp[row], lp1[0], atol=1e-10)
        assert torch.allclose(v[row], v1[0], atol=1e-10)


def _change_type_weights(mod, tau):
    # random, not constant: a constant shift would vanish in the LayerNorm
    gen = torch.Generator().manual_seed(tau)
    with torch.no_grad():
        r = mod.row[tau]
        mod.weight[r] += 0.5 * torch.randn(mod.weight[r].shape, generator=gen, dtype=mod.weight.dtype)
        mod.bias[r] += 0.5 * torch.randn(mod.bias[r].shape, generator=gen, dtype=mod.bias.dtype)


@pytest.mark.parametrize("method", HM)
def test_output_map_of_a_type_changes_only_cells_of_that_type(method):
    ac = _model(method, n_layers=1)
    bodies = _bodies()
    graph = ac.graphs(bodies)
    nodes, glob = _inputs(len(bodies))
    nodes, glob = nodes.double(), glob.double()
    before, _ = ac.actor(nodes, glob, graph)
    types = graph.types
    for tau in (1, 2, 3, 4):
        model = _model(method, n_layers=1)
        _change_type_weights(model.actor.layers[-1].out, tau)
        after, _ = model.actor(nodes, glob, graph)
        changed = (after - before).abs() > 1e-12
        assert (changed == (types == tau)).all(), f"type {tau}"


@pytest.mark.parametrize("method", HM)
def test_input_encoder_of_a_type_reaches_only_that_type_and_its_neighbours(method):
    ac = _model(method, n_layers=1)
    bodies = _bodies()
    graph = ac.graphs(bodies)
    nodes, glob = _inputs(len(bodies))
    nodes, glob = nodes.double(), glob.double()
    before, _ = ac.actor(nodes, glob, graph)
    for tau in range(5):
        model = _model(method, n_layers=1)
        _change_type_weights(model.actor.encoder, tau)
        after, _ = model.actor(nodes, glob, graph)
        changed = ((after - before).abs() > 1e-12).numpy()
        is_tau = (graph.types == tau).numpy()
        hears_tau = (graph.adj.numpy() & is_tau[:, None, :]).any(-1)
        assert (changed[is_tau]).all()
        assert not changed[~is_tau & ~hears_tau].any()
        assert changed[hears_tau & graph.targets.numpy()].all()


def test_empty_cells_never_updated_and_never_act():
    ac = _model("hm-n")
    bodies = _bodies()
    graph = ac.graphs(bodies)
    nodes, glob = _inputs(len(bodies))
    nodes, glob = nodes.double(), glob.double()
    _, _, states = ac.actor.encode(nodes, graph, return_states=True)
    empty = ~graph.node_mask
    for s in states[1:]:
        assert torch.equal(s[empty], states[0][empty])
    assert not torch.equal(states[-1][~empty], states[0][~empty])
    for method in METHODS:
        m = _model(method)
        g = m.graphs(bodies)
        assert torch.equal(m.mean_action(nodes, glob, g), m.act(nodes, glob, g, deterministic=True)[0])
        for det in (True, False):
            a, lp, _ = m.act(nodes, glob, g, deterministic=det)
            assert (a[~g.act_mask] == 0).all()
            assert (a[g.act_mask] != 0).all()
        # log-prob ignores non-actuator entries; value ignores empty cells' outputs
        noisy = a + 5.0 * (~g.act_mask)
        lp2, ent, v = m.evaluate_actions(nodes, glob, g, noisy)
        assert torch.allclose(lp, lp2)
        std = 0.9
        expect = (-0.5 * ((a - m._mean(nodes, glob, g)) / std) ** 2 - math.log(std)
                  - 0.5 * math.log(2 * math.pi))[g.act_mask].sum()
        assert torch.allclose(lp.sum(), expect)
        per_cell = 0.5 + 0.5 * math.log(2 * math.pi) + math.log(std)
        assert torch.allclose(ent, g.act_mask.sum(-1).double() * per_cell)
        out, _ = m.critic(nodes, glob, g)
        mask = g.node_mask.double()
        assert torch.allclose(v, (out * mask).sum(-1) / mask.sum(-1))


def test_metamorph_masks_empty_keys_amorpheus_does_not():
    body = _bodies()[0]
    nodes, glob = [t.double() for t in _inputs(1)]
    for method, masked in (("metamorph", True), ("amorpheus", False)):
        m = _model(method)
        sup = _jacobian_support(m.actor, nodes, glob, m.graphs([body]))
        filled = body.reshape(-1) != 0
        hears_empty = sup[np.ix_(filled, ~filled)].any()
        assert hears_empty != masked, method
        attn = m.attention(nodes.float().double(), glob, m.graphs([body]))
        assert len(attn) == (5 if method == "metamorph" else 3)
        assert attn[0].shape == ((1, 1, 25, 25) if method == "metamorph" else (1, 2, 25, 25))
        if masked:
            assert (attn[0][..., ~torch.as_tensor(filled)] == 0).all()


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16])
def test_metamorph_on_occupied_cells_equals_the_pass_over_all_cells(dtype):
    bodies = _bodies()
    m = _model("metamorph").to(torch.float64 if dtype == torch.float64 else torch.float32)
    if dtype == torch.bfloat16:
        m.set_precision("bf16")
    g = m.graphs(bodies)
    nodes, glob = [t.to(torch.float64 if dtype == torch.float64 else torch.float32) for t in _inputs(len(bodies))]
    occupied = g.node_mask
    results = {}
    for only in (True, False):
        m.actor.occupied_only = only
        m.zero_grad()
        out, _ = m._run(m.actor, nodes, glob, g)  # [B, 25]
        (out * occupied).sum().backward()
        results[only] = (out[occupied].detach(), [p.grad.clone() for p in m.actor.parameters()])
    (fast, g_fast), (ref, g_ref) = results[True], results[False]
    tol = {torch.float64: 1e-12, torch.float32: 1e-5, torch.bfloat16: 2e-2}[dtype]
    assert torch.allclose(fast, ref, atol=tol, rtol=tol)
    for a, b in zip(g_fast, g_ref):
        assert torch.allclose(a, b, atol=tol * max(1.0, b.abs().max().item()), rtol=tol)
    m.actor.occupied_only = True


def test_occupied_rows_list_the_filled_cells_and_pad_to_a_scratch_row():
    bodies = _bodies()
    g = _model("metamorph").graphs(bodies)
    rows = g.occupied()
    assert torch.equal(rows, g.node_mask.reshape(-1).nonzero().flatten())
    padded = g.occupied(64)
    assert padded.numel() % 64 == 0 and torch.equal(padded[: rows.numel()], rows)
    assert (padded[rows.numel():] == g.node_mask.numel()).all()
    with pytest.raises(ValueError, match="pad_to"):
        g.occupied(0)


def test_typed_linear_equals_per_row_loop():
    torch.manual_seed(0)
    lin = TypedLinear(8, 16, (1, 2, 4))
    types = torch.randint(0, 5, (40,))
    x = torch.randn(40, 8)
    perm = torch.argsort(types, stable=True)
    inv = torch.argsort(perm)
    counts = torch.bincount(types, minlength=5).tolist()
    y = lin.sorted_forward(split_sorted(x, TypeGroups(perm, inv, counts, None)))[inv]
    for i in range(40):
        t = int(types[i])
        ref = torch.zeros(16) if lin.row[t] < 0 else x[i] @ lin.weight[lin.row[t]] + lin.bias[lin.row[t]]
        assert torch.allclose(y[i], ref, atol=1e-6)


def test_relation_layouts():
    d = relation_layout("d")
    assert d.shared and d.n_local == 4 and d.n_global == 4
    n = relation_layout("n")
    assert not n.shared and n.n_local == 5 and n.n_global == 20
    nd = relation_layout("nd", 8)
    assert nd.n_local == 40 and nd.n_global == 160
    assert (relation_layout("n", convention="empty-target").groups[0] >= 0).all()


def test_registry_and_shapes_are_checked():
    with pytest.raises(ValueError, match="hm-d"):
        build("hm-x", 2)
    with pytest.raises(ValueError, match="unknown option"):
        build("hm-d", 2, nope=1)
    with pytest.raises(ValueError, match="graph options"):
        build("metamorph", 2, neighbourhood=8)
    with pytest.raises(ValueError, match="global_dim"):
        build("hm-n", 0)
    with pytest.raises(ValueError, match="neighbourhood"):
        build("hm-n", 2, neighbourhood=5)
    ac = build("hm-d", 6)
    g = ac.graphs(_bodies())
    nodes, glob = _inputs(4, 6)
    with pytest.raises(ValueError, match="globals"):
        ac.value(nodes, glob[:, :2], g)
    with pytest.raises(ValueError, match="nodes"):
        ac.value(nodes[:, :, :7], glob, g)
    with pytest.raises(ValueError, match="graph"):
        ac.value(nodes, glob, g[[0, 1]])
    with pytest.raises(ValueError):
        ac.graphs([np.zeros((5, 5), int)])
    with pytest.raises(ValueError):
        ac.graphs([np.ones((4, 4), int) * 3])


@pytest.mark.parametrize("method", ["hm-d", "amorpheus", "metamorph"])
def test_default_options_are_what_build_uses(method):
    from hmlib.models import default_options

    opts = default_options(method)
    expect = {"hm-d": (3, 0.02, 4), "amorpheus": (3, 0.02, None), "metamorph": (5, 0.02, None)}[method]
    assert (opts["n_layers"], opts["pos_std"], opts.get("neighbourhood")) == expect
    torch.manual_seed(0)
    a = build(method, 2)
    torch.manual_seed(0)
    b = build(method, 2, **opts)            # every option named at its default: the same network
    sa, sb = a.state_dict(), b.state_dict()
    assert sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)
    with pytest.raises(ValueError, match="unknown method"):
        default_options("hm-x")


def test_same_seed_same_model_dropout_off_by_default():
    a, b = _model("hm-n", seed=3), _model("hm-n", seed=3)
    for pa, pb in zip(a.parameters(), b.parameters()):
        assert torch.equal(pa, pb)
    nodes, glob = [t.double() for t in _inputs(4)]
    g = a.graphs(_bodies())
    a.train()
    assert torch.equal(a.value(nodes, glob, g), a.value(nodes, glob, g))


def test_parameter_counts_of_baselines_match_the_original():
    # the paper's code (G = 2): the baselines are unchanged in size
    assert build("amorpheus", 2).n_params() == 798_466
    assert build("metamorph", 2).n_params() == 3_340_802
    # HM: K, V for 5 source types, Q and output map only for the 4 target types (empties are never
    # updated), so two 128x128 maps + biases per layer fewer than the original's 5 x 4
    per_layer_saving = 2 * (128 * 128 + 128)
    assert build("hm-d", 2).n_params() == 2_131_714 - 2 * 3 * per_layer_saving
    assert build("hm-n", 2).n_params() == 2_524_930 - 2 * 3 * per_layer_saving


def test_gradients_reach_every_parameter():
    for method in METHODS:
        m = build(method, 2)
        g = m.graphs(_bodies())
        nodes, glob = _inputs(4)
        lp, _, v = m.evaluate_actions(nodes, glob, g, torch.randn(4, 25))
        (lp.sum() + v.sum()).backward()
        missing = [n for n, p in m.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
        assert not missing, f"{method}: no gradient for {missing}"


def test_bench_and_params_commands_print_json_last(capsys):
    import json

    from hmlib.bench.model import bench
    from hmlib.cli import main

    row = bench("hm-d", batch=8, infer_batch=8, bodies=3, seconds=0.0, warmup=1)
    for key in ("method", "batch", "params", "train_samples_per_s", "infer_samples_per_s", "threads"):
        assert key in row
    assert row["train_samples_per_s"] > 0 and row["params"] == build("hm-d", 2).n_params()
    assert main(["params"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert set(last["params"]) == set(METHODS) and last["params"]["amorpheus"] == 798_466
    assert main(["bench", "model", "--method", "amorpheus", "--batch", "4", "--infer-batch", "4",
                 "--seconds", "0", "--warmup", "0", "--threads", "1"]) == 0
    last = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert last["method"] == "amorpheus" and last["batch"] == 4 and last["threads"] == 1


def test_full_pass_switches_only_networks_that_skip_empty_cells(capsys):
    import json

    from hmlib.bench.model import bench
    from hmlib.cli import main
    from hmlib.models import use_full_pass

    m = build("metamorph", 2)
    assert use_full_pass(m) == 2  # actor and critic
    assert not m.actor.occupied_only and not m.critic.occupied_only
    assert build("metamorph", 2).actor.occupied_only  # the instance changed, not the class
    assert use_full_pass(build("amorpheus", 2)) == 0 and use_full_pass(build("hm-d", 2)) == 0
    assert use_full_pass(build("amorpheus", 2, mask_empty=True)) == 2
    row = bench("metamorph", batch=4, infer_batch=4, bodies=2, seconds=0.0, warmup=1, full_pass=True)
    assert row["cells"] == "all"
    with pytest.raises(ValueError, match="full-pass"):
        bench("hm-d", batch=4, infer_batch=4, bodies=2, seconds=0.0, warmup=0, full_pass=True)
    with pytest.raises(SystemExit, match="full-pass"):
        main(["bench", "train", "--method", "hm-d", "--profile", "smoke", "--threads", "1", "--no-eval",
              "--full-pass"])
    assert main(["bench", "model", "--method", "metamorph", "--batch", "4", "--infer-batch", "4",
                 "--seconds", "0", "--warmup", "0", "--threads", "1"]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["cells"] == "occupied"


@pytest.mark.parametrize("method", ["hm-n"])
def test_training_step_is_deterministic(method):
    torch.set_num_threads(2)
    try:
        results = []
        for _ in range(2):
            torch.manual_seed(11)
            m = build(method, 2)
            opt = torch.optim.Adam(m.parameters(), lr=1e-3)
            g = m.graphs(_bodies())[[0, 1, 2, 3, 2, 1]]
            nodes, glob = _inputs(6)
            for _ in range(1):
                lp, _, v = m.evaluate_actions(nodes, glob, g, torch.ones(6, 25))
                opt.zero_grad()
                (v.pow(2).mean() - lp.mean()).backward()
                opt.step()
            results.append(torch.cat([p.detach().flatten() for p in m.parameters()]))
        assert torch.equal(results[0], results[1])
    finally:
        torch.set_num_threads(1)


@pytest.mark.parametrize("method", HM)
@pytest.mark.parametrize("per_head", [False, True])
def test_source_side_and_target_side_aggregation_agree(method, per_head):
    ac = _model(method, per_head_messages=per_head, convention="empty-target" if per_head else "empty-source")
    layer = ac.actor.layers[0]
    graph = ac.graphs(_bodies())
    x = torch.randn(4, 25, 128, dtype=torch.float64)
    outs = []
    for side in (False, True):
        layer.target_side = side
        outs.append(layer(x, graph)[0])
    assert torch.allclose(outs[0], outs[1], atol=1e-10)


def test_baseline_type_embedding_option():
    nodes, glob = _inputs(2)
    a, b = np.full((5, 5), 3), np.full((5, 5), 4)
    for method in ("amorpheus", "metamorph"):
        torch.manual_seed(0)
        m = build(method, 2, type_embedding=True)
        g = m.graphs([a, b])
        same = torch.stack([nodes[0], nodes[0]])
        out, _ = m.actor(same, torch.stack([glob[0], glob[0]]), g)
        assert not torch.allclose(out[0], out[1])          # types seen
        torch.manual_seed(0)
        plain = build(method, 2)
        out, _ = plain.actor(same, torch.stack([glob[0], glob[0]]), plain.graphs([a, b]))
        assert torch.allclose(out[0], out[1])              # the default baselines are type-blind


# ----------------------------------------------------------------------------- bfloat16 compute


@pytest.mark.parametrize("method,conv,nb", [("hm-d", "empty-source", 4), ("hm-n", "empty-source", 4),
                                            ("hm-nd", "empty-source", 4), ("hm-d", "empty-target", 8)])
def test_bf16_layer_equals_per_node_reference(method, conv, nb):
    """The layer run in bfloat16 (float32 parameters, bf16 input) matches the float64 per-node
    formula within bf16 rounding (8 bits of mantissa: relative error ~4e-3 per op)."""
    torch.manual_seed(0)
    ac = build(method, 2, convention=conv, neighbourhood=nb)
    layer = ac.actor.layers[0]
    bodies = _bodies()
    graph = ac.graphs(bodies)
    x = torch.randn(len(bodies), 25, 128)
    y, _ = layer(x.bfloat16(), graph)
    assert y.dtype == torch.bfloat16
    kind = {"hm-d": "d", "hm-n": "n", "hm-nd": "nd"}[method]
    ref_layer = build(method, 2, convention=conv, neighbourhood=nb).double()
    ref_layer.load_state_dict(ac.state_dict())
    for i, body in enumerate(bodies):
        ref = _reference_layer(ref_layer.actor.layers[0], x[i].double(), body, kind, conv, nb)
        upd, ref_upd = y[i].double() - x[i].bfloat16().double(), ref - x[i].double()  # the messages' part
        err = (upd - ref_upd).abs().max().item()
        assert err < 0.03 * ref_upd.abs().max().item(), f"body {i}: max error {err}"
    # and it is not float32 in disguise: the bf16 result differs from the float32 one
    y32, _ = layer(x, graph)
    assert not torch.allclose(y.float(), y32, atol=1e-6)


@pytest.mark.parametrize("method", METHODS)
def test_bf16_precision_keeps_float32_interface_and_parameters(method):
    torch.manual_seed(0)
    ac = build(method, 2).set_precision("bf16")
    assert ac.precision == "bf16"
    bodies = _bodies()
    ids = np.array([0, 1, 2, 3, 1])
    nodes, glob = _inputs(len(ids))
    graph = ac.graphs(bodies)[ids]
    a, lp, v = ac.act(nodes, glob, graph)
    assert a.dtype == lp.dtype == v.dtype == torch.float32
    lp2, _, v2 = ac.evaluate_actions(nodes, glob, graph, a)
    (lp2.sum() + v2.sum()).backward()
    assert all(p.dtype == torch.float32 for p in ac.parameters())
    assert all(p.grad is None or p.grad.dtype == torch.float32 for p in ac.parameters())
    mu32 = build(method, 2)
    mu32.load_state_dict(ac.state_dict())
    ref = mu32.mean_action(nodes, glob, graph)
    got = ac.mean_action(nodes, glob, graph)
    assert torch.allclose(got, ref, atol=0.05 * ref.abs().max().item() + 1e-3)
    with pytest.raises(ValueError, match="precision"):
        ac.set_precision("fp16")



def test_padded_type_groups_round_trip():
    m = build("hm-d", 2)
    g = m.graphs(_bodies())[[0, 1, 2, 3, 2, 1]]
    plain, padded = g.type_groups(), g.type_groups(8)
    assert plain.pad is None and all(c % 8 == 0 for c in padded.counts)
    assert [(-(-n // 8)) * 8 for n in plain.counts] == padded.counts
    assert len(padded.perm) - len(padded.pad) == g.types.numel() == len(padded.inv)
    is_pad = torch.zeros(len(padded.perm), dtype=torch.bool)
    is_pad[padded.pad] = True
    x = torch.randn(g.types.numel(), 3, requires_grad=True)
    segs = split_sorted(x, padded)
    sorted_types = torch.cat([g.types.reshape(-1)[padded.perm][s] for s in
                              torch.arange(len(padded.perm)).split(padded.counts)])
    for t, seg_idx in enumerate(torch.arange(len(padded.perm)).split(padded.counts)):
        real = seg_idx[~is_pad[seg_idx]]
        assert (sorted_types[real] == t).all()             # every real row sits in its type's segment
    from hmlib.models.common import unsort
    y = unsort(torch.cat(segs) * 2, padded)
    assert torch.equal(y, x * 2)
    y.sum().backward()
    assert torch.equal(x.grad, torch.full_like(x, 2.0))  # pad rows (copies of row 0) send back nothing


@pytest.mark.parametrize("method", HM)
def test_shape_padding_changes_no_number(method, monkeypatch):
    """The bf16 path pads type segments (fixed matmul shapes); forced in fp32, outputs and
    gradients equal the unpadded ones."""
    import hmlib.models.hgt as hgt

    g_idx = [0, 1, 2, 3, 2, 1]
    out = {}
    for bucket in (1, 16):
        monkeypatch.setattr(hgt, "shape_bucket", lambda dtype, b=bucket: b)
        torch.manual_seed(3)
        m = build(method, 2)
        g = m.graphs(_bodies())[g_idx]
        nodes, glob = _inputs(len(g_idx))
        lp, _, v = m.evaluate_actions(nodes, glob, g, torch.ones(len(g_idx), 25))
        (v.pow(2).mean() - lp.mean()).backward()
        out[bucket] = (lp.detach(), v.detach(), [p.grad.clone() for p in m.parameters()])
    assert torch.allclose(out[1][0], out[16][0], atol=1e-5) and torch.allclose(out[1][1], out[16][1], atol=1e-5)
    for a, b in zip(out[1][2], out[16][2]):
        assert torch.allclose(a, b, atol=1e-6, rtol=1e-4)


def test_metamorph_ablation_options_set_the_init_and_the_mask():
    """The paper-code settings of the MetaMorph ablations: position-embedding scale, embedding
    bias, empty cells as keys; every option keeps the shapes and runs in bf16."""
    torch.manual_seed(0)
    base = build("metamorph", 2).actor
    assert base.pos.std().item() == pytest.approx(0.02, rel=0.1)
    assert torch.count_nonzero(base.embed.bias) == 0
    torch.manual_seed(0)
    paper = build("metamorph", 2, pos_std=1.0, embed_bias="default", mask_empty=False)
    net = paper.actor
    assert net.pos.std().item() == pytest.approx(1.0, rel=0.1)                  # N(0, 1), as randn
    bound = 1 / math.sqrt(8)
    b = net.embed.bias.detach()
    assert b.abs().max() <= bound and b.std().item() == pytest.approx(bound / math.sqrt(3), rel=0.25)  # U(+-1/sqrt(8))
    body = _bodies()[0]
    nodes, glob = [t.double() for t in _inputs(1)]
    dbl = _model("metamorph", pos_std=1.0, embed_bias="default", mask_empty=False)
    sup = _jacobian_support(dbl.actor, nodes, glob, dbl.graphs([body]))
    filled = body.reshape(-1) != 0
    assert sup[np.ix_(filled, ~filled)].any()                                  # empty cells are heard
    for prec in ("fp32", "bf16"):
        paper.set_precision(prec)
        n, g = _inputs(3)
        lp, ent, v = paper.evaluate_actions(n, g, paper.graphs(_bodies()[:3]), torch.zeros(3, 25))
        assert lp.shape == ent.shape == v.shape == (3,) and torch.isfinite(lp).all()
    with pytest.raises(ValueError, match="embed_bias must be one of zero, default"):
        build("metamorph", 2, embed_bias="kaiming")


@pytest.mark.parametrize("method, n_layers", [("metamorph", 5), ("amorpheus", 3)])
def test_identical_layers_start_as_copies_and_then_learn_apart(method, n_layers):
    """``identical_layers=True``: every block of actor and critic starts with the first block's
    weights (as nn.TransformerEncoder's deep copies), in its own tensors, so training moves each
    block on its own; the default draws each block apart. Shapes and outputs stay those of the model."""
    def blocks_equal(net):
        first = net.layers[0].state_dict()
        return [all(torch.equal(first[k], v) for k, v in blk.state_dict().items()) for blk in net.layers[1:]]

    torch.manual_seed(0)
    base = build(method, 2)
    torch.manual_seed(0)
    same = build(method, 2, identical_layers=True)
    for net in (same.actor, same.critic):
        assert len(net.layers) == n_layers and all(blocks_equal(net))
        assert net.layers[0].qkv.weight.data_ptr() != net.layers[1].qkv.weight.data_ptr()
    assert not any(blocks_equal(base.actor)) and not any(blocks_equal(base.critic))
    g = same.graphs(_bodies()[:3])
    nodes, glob = _inputs(3)
    for prec in ("bf16", "fp32"):
        same.set_precision(prec)
        lp, _, v = same.evaluate_actions(nodes, glob, g, torch.zeros(3, 25))
        assert lp.shape == v.shape == (3,) and torch.isfinite(lp).all() and torch.isfinite(v).all()
    (v.pow(2).mean() - lp.mean()).backward()
    with torch.no_grad():
        for p in same.parameters():
            if p.grad is not None:
                p -= 0.1 * p.grad
    assert not any(blocks_equal(same.actor))

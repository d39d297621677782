"""The backbones' faster paths compute what the paths they replace compute (CPU; float64, float32 and bf16).

Each faster path keeps the one it replaces selectable by a class attribute (for the GPU benchmark's
before-vs-after): ``GATLayer.aggregate`` ("gather_table" or "embedding_bag" / "gather"),
``TransformerBackbone.expand_by`` ("broadcast" / "repeat_interleave"), ``CNNBackbone.layout`` ("channels_last" /
"ncl"); the CNN's interpolation matrix is made once (the buffer ``upsampling``) instead of at every step.
"""

import itertools

import pytest
import torch

from mgwarp.model import ModelConfig, build_model, flops_per_sample
from mgwarp.model.backbones import (
    CNNBackbone,
    GATLayer,
    GNNBackbone,
    TransformerBackbone,
    TransformerBlock,
    cnn_token_length,
    linear_upsampling,
)
from mgwarp.model.fusion import AdditiveFusion
from mgwarp.model.neighbours import (
    gather_bits,
    gather_neighbours,
    gather_rows,
    group_size,
    grouped_neighbour_sum,
    knn_graph,
    morton_order,
    neighbour_sum,
    neighbour_tables,
    permute_nodes,
    permuted_graph,
    union_neighbour_sum,
    union_tables,
)
from mgwarp.model.profiling import training_step_flops

#: bf16 autocast: how far the faster path's loss and gradients may be from the old path's, relative to the
#: largest entry of each tensor (both paths round their inputs to bf16 and sum in float32; they differ in where
#: partial sums are rounded to bf16). Measured on this test's models: the GNN's gradients within 0.75 % of each
#: tensor's largest entry ("grouped": 1.7 %, layers.1.att_src, whose gradient is a small difference of large
#: terms), the CNN's and the GNN's losses within 0.2 %, the Transformer's paths bit-equal.
BF16_RTOL = 2e-2
#: The GNN's heads-first paths ("grouped", "union") under bf16 autocast against "gather": their softmax and sums
#: run in other layouts and orders, the union path's layers on the nodes in Z-order, which reorders the bf16
#: sums over the nodes. Measured (CPU autocast, whose layer norms and softmax run in bf16): att_dst of layer 1
#: 2.8 % of its largest entry on both paths (an ill-conditioned gradient: the softmax over j does not see
#: s_dst[i] but through the leaky ReLU's kink, so it is a small difference of large terms), the union path's
#: layer-norm biases 2.6 %; every other tensor within 1.3 %.
HEADS_FIRST_BF16_RTOL = 4e-2


def _config(backbone: str, **overrides) -> ModelConfig:
    fields = dict(n_points=70, n_dof=5, width=32, depth=2, encoder_hidden=16, knn=6, patch_size=4, heads=2)
    return ModelConfig(backbone=backbone, noise_std=0.3, **(fields | overrides))


def _batch(config: ModelConfig, size: int = 3):
    g = torch.Generator().manual_seed(1)
    m0 = torch.rand(size, config.n_points, 3, generator=g)
    return m0, 0.05 * torch.randn(size, config.n_points, 3, generator=g), torch.randn(size, config.n_dof, generator=g)


def _reference_sum(y: torch.Tensor, alpha: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """sum_j alpha[b, i, j, h] y[b, nbr[i, j]] by an explicit gather, (B, N, H, C)."""
    gathered = y[:, neighbors]  # (B, N, k, C)
    return torch.einsum("bnkh,bnkc->bnhc", alpha, gathered)


def _assert_equal_with_gradients(got: torch.Tensor, want: torch.Tensor, inputs: tuple) -> None:
    """``got`` equals ``want``, and so do their gradients with respect to ``inputs`` (float64 to 1e-12, else 1e-6)."""
    weights = torch.randn_like(want)
    grads = [torch.autograd.grad((out * weights).sum(), inputs) for out in (got, want)]
    tol = 1e-12 if want.dtype == torch.float64 else 1e-6
    torch.testing.assert_close(got, want, rtol=tol, atol=tol)
    for a, b in zip(*grads, strict=True):
        torch.testing.assert_close(a, b, rtol=tol, atol=tol)


def test_neighbour_tables_list_every_edge_once_per_head_and_batch():
    """Brute force: forward bag (b, i, h) holds b N + nbr[i, j] for j = 0..k-1; reverse bag (b, m) holds, for
    every (i, j) with nbr[i, j] = m and every head h, the row (b N + i) H + h and the weight ((b N + i) H + h) k + j."""
    torch.manual_seed(0)
    n, k, batch, heads = 9, 3, 2, 2
    nbr = knn_graph(torch.rand(n, 3), k)
    tables = neighbour_tables(nbr, batch, heads)
    assert all(t.dtype == torch.int32 for t in tables)
    for b, i, h in itertools.product(range(batch), range(n), range(heads)):
        assert tables.forward[(b * n + i) * heads + h].tolist() == (b * n + nbr[i]).tolist()
    assert tables.edges.tolist() == [b * n + int(m) for b in range(batch) for m in nbr.reshape(-1)]
    edge_offsets = tables.edge_offsets.tolist() + [len(tables.edge_reverse)]
    for b, m in itertools.product(range(batch), range(n)):
        got = sorted(tables.edge_reverse[edge_offsets[b * n + m] : edge_offsets[b * n + m + 1]].tolist())
        assert got == [b * n * k + e for e in range(n * k) if nbr.reshape(-1)[e] == m], (b, m)
    offsets = tables.reverse_offsets.tolist() + [len(tables.reverse)]
    assert offsets[0] == 0 and all(a <= c for a, c in zip(offsets, offsets[1:], strict=False))
    for b, m in itertools.product(range(batch), range(n)):
        lo, hi = offsets[b * n + m], offsets[b * n + m + 1]
        got = sorted(zip(tables.reverse[lo:hi].tolist(), tables.reverse_weight[lo:hi].tolist(), strict=True))
        want = sorted(
            ((b * n + i) * heads + h, ((b * n + i) * heads + h) * k + j)
            for i, j, h in itertools.product(range(n), range(k), range(heads))
            if nbr[i, j] == m
        )
        assert got == want, (b, m)


def test_neighbour_tables_refuse_indices_outside_the_graph():
    with pytest.raises(ValueError, match=r"must lie in \[0, 4\)"):
        neighbour_tables(torch.tensor([[0, 4], [1, 2], [2, 3], [3, 0]]), 2, 1)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_neighbour_sum_equals_the_gathered_product_with_its_gradients(dtype):
    torch.manual_seed(2)
    n, k, batch, heads, c = 13, 4, 3, 2, 5
    nbr = knn_graph(torch.rand(n, 3), k)
    y0, a0 = torch.randn(batch, n, c, dtype=dtype), torch.rand(batch, n, k, heads, dtype=dtype)
    weights = torch.randn(batch, n, heads, c, dtype=dtype)
    tables = neighbour_tables(nbr, batch, heads)
    results = []
    for fn in (lambda y, a: neighbour_sum(y, a, tables), lambda y, a: _reference_sum(y, a, nbr)):
        y, a = y0.clone().requires_grad_(True), a0.clone().requires_grad_(True)
        out = fn(y, a)
        (out * weights).sum().backward()
        results.append((out.detach(), y.grad, a.grad))
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-6}
    for name, got, want in zip(("sum", "d y", "d alpha"), *results, strict=True):
        torch.testing.assert_close(got, want, msg=name, **tol)


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_gather_neighbours_equals_indexing_with_its_gradient(dtype):
    torch.manual_seed(4)
    n, k, batch, c = 13, 4, 3, 5
    nbr = knn_graph(torch.rand(n, 3), k)
    x0, weights = torch.randn(batch, n, c, dtype=dtype), torch.randn(batch, n, k, c, dtype=dtype)
    results = []
    for fn in (lambda x: gather_neighbours(x, nbr, neighbour_tables(nbr, batch, 1)), lambda x: x[:, nbr]):
        x = x0.clone().requires_grad_(True)
        out = fn(x)
        (out * weights).sum().backward()
        results.append((out.detach(), x.grad))
    assert torch.equal(results[0][0], results[1][0])
    tol = {"rtol": 1e-12, "atol": 1e-12} if dtype == torch.float64 else {"rtol": 1e-5, "atol": 1e-6}
    torch.testing.assert_close(results[0][1], results[1][1], **tol)


def test_gather_neighbours_in_bf16_rounds_the_summed_gradient_once():
    """In another dtype: the values of gather_rows (bit-equal); the gradient is the float32 sum of the bf16 edge
    gradients rounded once to bf16 (gather_rows sums them in float32 and keeps float32), in x's dtype: the two
    within bf16 rounding (2**-8 relative)."""
    torch.manual_seed(5)
    nbr = knn_graph(torch.rand(11, 3), 4)
    x0, weights = torch.randn(2, 11, 6), torch.randn(2, 11, 4, 6)
    results = []
    for fn in (
        lambda x: gather_neighbours(x, nbr, neighbour_tables(nbr, 2, 1), torch.bfloat16),
        lambda x: gather_rows(x, nbr.reshape(-1), torch.bfloat16).view(2, 11, 4, 6),
    ):
        x = x0.clone().requires_grad_(True)
        out = fn(x)
        (out * weights.bfloat16()).sum().backward()
        results.append((out.detach(), x.grad))
    (out_table, grad_table), (out_rows, grad_rows) = results
    assert out_table.dtype == torch.bfloat16 and torch.equal(out_table, out_rows)
    assert grad_table.dtype == torch.float32 and torch.equal(grad_table, grad_table.bfloat16().float())
    torch.testing.assert_close(grad_table, grad_rows, rtol=2**-8, atol=1e-6)  # within bf16 rounding of the sum


def test_gather_neighbours_refuses_tables_of_another_batch_size():
    nbr = knn_graph(torch.rand(8, 3), 3)
    with pytest.raises(ValueError, match="do not match tables of"):
        gather_neighbours(torch.randn(2, 8, 4), nbr, neighbour_tables(nbr, 3, 1))


def test_neighbour_sum_in_another_dtype_returns_it_and_the_inputs_gradients_in_theirs():
    torch.manual_seed(3)
    nbr = knn_graph(torch.rand(8, 3), 3)
    y = torch.randn(2, 8, 4, dtype=torch.float64, requires_grad=True)
    a = torch.rand(2, 8, 3, 2, dtype=torch.float64, requires_grad=True)
    out = neighbour_sum(y, a, neighbour_tables(nbr, 2, 2), torch.float32)
    assert out.dtype == torch.float32
    out.sum().backward()
    assert y.grad.dtype == a.grad.dtype == torch.float64
    want = _reference_sum(y.detach().float(), a.detach().float(), nbr)
    torch.testing.assert_close(out.detach(), want, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize(("batch", "n", "group"), [(3, 10, 8), (2, 12, 4), (3, 7, 8), (1, 5, 1)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_grouped_neighbour_sum_equals_the_gathered_product_with_its_gradients(batch, n, group, dtype):
    """Against an explicit gather and einsum, for groups of 8, 4, 2 and 1 nodes (B N = 30, 24, 21, 5: the
    largest power of two <= group dividing B N), with both gradients; float64 to 1e-12, float32 to 1e-6."""
    torch.manual_seed(0)
    k, heads, c = 4, 3, 5
    nbr = knn_graph(torch.rand(n, 3), k)
    y = torch.randn(batch, n, c, dtype=dtype, requires_grad=True)
    alpha = torch.rand(batch, n, heads, k, dtype=dtype, requires_grad=True)
    got = grouped_neighbour_sum(y, alpha, nbr, neighbour_tables(nbr, batch, heads), group=group)
    want = _reference_sum(y, alpha.transpose(2, 3), nbr)
    _assert_equal_with_gradients(got, want, (y, alpha))


def test_grouped_neighbour_sum_in_bf16_returns_the_inputs_gradients_in_their_dtypes():
    """Under a compute dtype of bf16: the sum in bf16 within its rounding of the float64 sum of the bf16-rounded
    inputs; float32 gradients, within bf16 rounding (2 %) of the float64 ones."""
    torch.manual_seed(1)
    nbr = knn_graph(torch.rand(16, 3), 4)
    y = torch.randn(2, 16, 8, requires_grad=True)
    alpha = torch.rand(2, 16, 2, 4, requires_grad=True)
    got = grouped_neighbour_sum(y, alpha, nbr, neighbour_tables(nbr, 2, 2), torch.bfloat16)
    assert got.dtype == torch.bfloat16
    y64, a64 = (t.detach().to(torch.bfloat16).double().requires_grad_(True) for t in (y, alpha))
    want = _reference_sum(y64, a64.transpose(2, 3), nbr)
    torch.testing.assert_close(got.double(), want, rtol=1e-2, atol=1e-2)
    weights = torch.randn(want.shape, dtype=torch.float64)
    (got.double() * weights).sum().backward()
    (want * weights).sum().backward()
    for t, ref in ((y, y64), (alpha, a64)):
        assert t.grad.dtype == torch.float32
        torch.testing.assert_close(t.grad.double(), ref.grad, rtol=0, atol=2e-2 * float(ref.grad.abs().max()))


@pytest.mark.parametrize(("batch", "n", "group"), [(3, 40, 16), (2, 12, 4), (3, 7, 8), (1, 5, 1)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_union_neighbour_sum_equals_the_gathered_product_with_its_gradients(batch, n, group, dtype):
    """Against an explicit gather and einsum, for groups of 16, 4, 1 and 1 nodes, on a graph in Z-order, with both
    gradients; float64 to 1e-12, float32 to 1e-6."""
    torch.manual_seed(0)
    k, heads, c = 6 if n >= 6 else 3, 3, 5
    points = torch.rand(n, 3)
    nbr = knn_graph(points[morton_order(points)], k)
    tables = union_tables(nbr, batch, heads, group)
    y = torch.randn(batch, n, c, dtype=dtype, requires_grad=True)
    alpha = torch.rand(batch, n, heads, k, dtype=dtype, requires_grad=True)
    got = union_neighbour_sum(y, alpha, tables)
    want = _reference_sum(y, alpha.transpose(2, 3), nbr)
    _assert_equal_with_gradients(got, want, (y, alpha))


def test_union_tables_list_every_groups_distinct_neighbours_once():
    """Brute force: group x of R consecutive (b, i) holds the distinct rows b N + nbr[i, j] of its members (then
    padding with its first row), alpha's entry (b, i, h, j) lands in row (i mod R) H + h at that row's column, and
    the reverse bags hold every real union slot of a row once; in Z-order unions are smaller than R k."""
    torch.manual_seed(0)
    n, k, batch, heads, group = 24, 4, 2, 2, 8
    points = torch.rand(n, 3)
    nbr = knn_graph(points[morton_order(points)], k)
    t = union_tables(nbr, batch, heads, group)
    r, x = t.group, batch * n // t.group
    u = t.union.numel() // x
    union = t.union.view(x, u).long()
    rows = [b * n + int(m) for b in range(batch) for m in nbr.reshape(-1)]
    seen = set()
    for g in range(x):
        members = range(g * r, (g + 1) * r)
        distinct = sorted({rows[f * k + j] for f in members for j in range(k)})
        assert union[g, : len(distinct)].tolist() == distinct and set(union[g].tolist()) == set(distinct)
        for f, h, j in itertools.product(members, range(heads), range(k)):
            pos = int(t.positions[(f * heads + h) * k + j])
            assert pos // u == g * r * heads + (f - g * r) * heads + h and union[g, pos % u] == rows[f * k + j]
        seen |= {g * u + p for p in range(len(distinct))}
    offsets = t.reverse_offsets.tolist() + [len(t.reverse)]
    assert sorted(t.reverse.tolist()) == sorted(seen)
    for node in range(batch * n):
        bag = t.reverse[offsets[node] : offsets[node + 1]].long()
        assert all(union.view(-1)[bag] == node), node
    assert u < r * k


def test_morton_order_and_the_permuted_graph():
    torch.manual_seed(0)
    points = torch.rand(50, 3)
    order = morton_order(points)
    assert sorted(order.tolist()) == list(range(50))
    step = (points[order][1:] - points[order][:-1]).norm(dim=1).mean()
    assert step < 0.6 * (points[1:] - points[:-1]).norm(dim=1).mean()  # consecutive points are nearer
    nbr = knn_graph(points, 5)
    graph = permuted_graph(nbr, order, 2, 3)
    assert torch.equal(graph.order[graph.inverse], torch.arange(50))
    assert torch.equal(graph.order[graph.neighbors], nbr[graph.order])  # the same edges, renumbered
    x = torch.randn(2, 50, 4, dtype=torch.float64, requires_grad=True)
    moved = permute_nodes(x, graph.order, graph.inverse)
    assert torch.equal(moved, x[:, graph.order])
    weights = torch.randn_like(moved)
    (moved * weights).sum().backward()
    assert torch.equal(x.grad, weights[:, graph.inverse])
    with pytest.raises(ValueError, match="must be a permutation"):
        permuted_graph(nbr, torch.zeros(50, dtype=torch.int64), 2, 3)


def test_gather_bits_copies_rows_as_wider_integers():
    torch.manual_seed(0)
    index = torch.tensor([3, 0, 3, 1])
    for dtype, c in ((torch.bfloat16, 128), (torch.bfloat16, 6), (torch.float32, 3), (torch.float64, 2)):
        x = torch.randn(2, 4, c).to(dtype)
        assert torch.equal(gather_bits(x, index), x.index_select(1, index))
    assert [group_size(rows, 8) for rows in (30, 24, 21, 5, 256 * 1038)] == [2, 8, 1, 1, 8]


def test_grouped_neighbour_sum_refuses_mismatched_shapes_and_missing_tables():
    nbr = knn_graph(torch.rand(8, 3), 3)
    y = torch.randn(2, 8, 4, requires_grad=True)
    with pytest.raises(ValueError, match=r"is not \(B, N, H, k\)"):
        grouped_neighbour_sum(y, torch.rand(2, 8, 3, 2), nbr, neighbour_tables(nbr, 2, 2))
    with pytest.raises(ValueError, match="do not match tables of 72 edges"):
        grouped_neighbour_sum(y, torch.rand(2, 8, 2, 3), nbr, neighbour_tables(nbr, 3, 2))
    with pytest.raises(ValueError, match="needs the graph's tables"):
        grouped_neighbour_sum(y, torch.rand(2, 8, 2, 3), nbr, None)


def test_neighbour_sum_refuses_tables_of_another_batch_size():
    nbr = knn_graph(torch.rand(8, 3), 3)
    with pytest.raises(ValueError, match="do not match tables made for"):
        neighbour_sum(torch.randn(2, 8, 4), torch.rand(2, 8, 3, 2), neighbour_tables(nbr, 3, 2))


def test_gnn_backbone_keeps_its_tables_per_batch_size_and_remakes_them_for_a_loaded_graph():
    config = _config("gnn")
    torch.manual_seed(0)
    model = GNNBackbone(config, torch.rand(config.n_points, 3))
    other = GNNBackbone(config, torch.rand(config.n_points, 3))
    z = torch.randn(3, config.n_points, config.width)
    model(z), model(z[:2]), model(z)  # the "union" path: the renumbered graph and its tables
    assert sorted(key[0] for key in model._permuted) == [2, 3] and model._tables == {}
    model.load_state_dict(other.state_dict())  # another graph, written into the same buffer
    torch.testing.assert_close(model(z)[1], other(z)[1], rtol=0, atol=0)
    assert len(model._permuted) == 3
    for layer in model.layers:
        layer.aggregate = "gather_table"
    model(z), model(z[:2])
    assert sorted(key[0] for key in model._tables) == [2, 3]


@pytest.mark.parametrize("aggregate", ["grouped", "union", "gather_table", "embedding_bag"])
def test_gnn_inference_gathers_and_makes_no_tables(aggregate, monkeypatch):
    """Without a gradient to record (evaluation, the learned controller) every path gathers, with the values of
    "gather", and makes no index tables (which cannot be made inside a CUDA-graph capture)."""
    config = _config("gnn")
    torch.manual_seed(0)
    model = GNNBackbone(config, torch.rand(config.n_points, 3)).eval()
    z = torch.randn(5, config.n_points, config.width)
    monkeypatch.setattr(GATLayer, "aggregate", "gather")
    with torch.no_grad():
        want = model(z)
    monkeypatch.setattr(GATLayer, "aggregate", aggregate)
    with torch.no_grad():
        got = model(z)
    assert model._tables == {}
    for a, b in zip(got, want, strict=True):
        assert torch.equal(a, b)
    model(z.requires_grad_(True))  # training: the tables of that batch size
    tables = model._permuted if aggregate == "union" else model._tables
    assert [key[0] for key in tables] == [5]


def _loss_and_grads(model, config, precision: str, device: str = "cpu"):
    model.zero_grad()
    dtype = torch.float64 if precision == "float64" else torch.float32
    m0, dm, dq = (x.to(device, dtype) for x in _batch(config))
    generator = torch.Generator(device).manual_seed(5)
    with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=precision == "bf16"):
        losses = model.loss(m0, dm, dq, generator=generator)
    losses["loss"].backward()
    grads = {name: p.grad.clone() for name, p in model.named_parameters() if p.grad is not None}
    return {k: v.detach() for k, v in losses.items()}, grads


#: (backbone, (class, attribute), faster value, old value)
PATHS = [
    ("gnn", (GATLayer, "aggregate"), "grouped", "gather"),
    ("gnn", (GATLayer, "aggregate"), "union", "gather"),
    ("gnn", (GATLayer, "score_columns"), 64, 8),
    ("gnn", (GATLayer, "aggregate"), "gather_table", "gather"),
    ("gnn", (GATLayer, "aggregate"), "embedding_bag", "gather"),
    ("transformer", (TransformerBackbone, "expand_by"), "broadcast", "repeat_interleave"),
    ("transformer", (TransformerBlock, "split"), "unbind", "permute"),
    ("transformer", (TransformerBackbone, "pad_in_compute_dtype"), True, False),
    ("transformer", (TransformerBackbone, "mse_by"), "tokens", "points"),
    ("cnn", (CNNBackbone, "layout"), "channels_last", "ncl"),
    ("mlp", (AdditiveFusion, "fused"), True, False),
    ("transformer", (AdditiveFusion, "fused"), True, False),
]
#: Relative tolerance of the losses, and of each gradient against its tensor's largest entry, by precision.
TOLERANCE = {"float64": 1e-10, "float32": 1e-5, "bf16": BF16_RTOL}


@pytest.mark.parametrize("precision", ["float64", "float32", "bf16"])
@pytest.mark.parametrize(("backbone", "attribute", "fast", "old"), PATHS, ids=[f"{p[0]}-{p[2]}" for p in PATHS])
def test_a_training_step_of_the_faster_path_equals_the_old_one(
    backbone, attribute, fast, old, precision, device, monkeypatch
):
    """The whole model's losses and every parameter gradient with the faster and the old path of one backbone,
    in float64, float32 and under bf16 autocast (:data:`TOLERANCE`), on every device (on CUDA: cuBLAS, cuDNN's
    attention and the CUDA gathers and ``embedding_bag`` sums that the GPU trains with).

    The CNN's gradients are compared in float64 only: its BatchNorm layers subtract the mean of the incoming
    gradient, which leaves small differences of large terms, so two summation orders of the same float32
    convolution give gradients up to 16 % of a tensor's largest entry apart (bf16: 77 %), where float64 gives
    them equal to 1e-13: the two layouts compute the same function, whose float32 gradient is that sensitive."""
    if precision == "float32" and torch.device(device).type == "cuda":  # float32, not TF32 (cuDNN's default)
        monkeypatch.setattr(torch.backends.cudnn, "allow_tf32", False)
        monkeypatch.setattr(torch.backends.cuda.matmul, "allow_tf32", False)
    config = _config(backbone)
    torch.manual_seed(0)
    reference = torch.rand(config.n_points, 3) if backbone == "gnn" else None
    model = build_model(config, reference).to(device).train()
    if precision == "float64":
        model = model.double()
    cls, name = attribute
    results = {}
    for value in (fast, old):
        monkeypatch.setattr(cls, name, value)
        results[value] = _loss_and_grads(model, config, precision, device)
    (loss_fast, grads_fast), (loss_old, grads_old) = results[fast], results[old]
    assert float(loss_fast["loss_g"]) > 0 and grads_fast.keys() == grads_old.keys()
    tol = TOLERANCE[precision]
    if precision == "bf16" and fast in ("grouped", "union"):
        tol = HEADS_FIRST_BF16_RTOL
    for key in ("loss", "loss_m", "loss_g"):
        torch.testing.assert_close(
            loss_fast[key], loss_old[key], rtol=tol, atol=0.0, msg=lambda m, key=key: f"{key}: {m}"
        )
    if backbone == "cnn" and precision != "float64":
        return
    for key, grad in grads_fast.items():
        atol = tol * float(grads_old[key].abs().max()) + 1e-30
        torch.testing.assert_close(grad, grads_old[key], rtol=0.0, atol=atol, msg=lambda m, key=key: f"{key}: {m}")


def test_the_faster_paths_are_the_defaults_and_the_old_values_are_named_in_errors():
    assert (GATLayer.aggregate, TransformerBackbone.expand_by, CNNBackbone.layout) == (
        "union",
        "broadcast",
        "channels_last",
    )
    assert (TransformerBlock.split, TransformerBackbone.pad_in_compute_dtype) == ("unbind", True)
    assert TransformerBackbone.mse_by == "tokens" and GATLayer.score_columns == 64 and AdditiveFusion.fused
    block = TransformerBlock(8, 2, 0.0)
    block.split = "chunk"
    with pytest.raises(ValueError, match="split must be 'unbind' or 'permute'"):
        block(torch.randn(1, 3, 8))
    layer = GATLayer(8, 2, 0.0)
    layer.aggregate = "scatter"
    names = "'union', 'grouped', 'gather_table', 'gather', 'embedding_bag'"
    with pytest.raises(ValueError, match=f"aggregate must be one of {names}"):
        layer(torch.randn(1, 5, 8), knn_graph(torch.rand(5, 3), 2))
    transformer = TransformerBackbone(_config("transformer"))
    transformer.expand_by = "tile"
    with pytest.raises(ValueError, match="expand_by must be 'broadcast' or 'repeat_interleave'"):
        transformer.expand(torch.randn(1, 18, 4))


@pytest.mark.parametrize("n_points", [70, 72])  # the last token padded (70 = 17 x 4 + 2), or not
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32, torch.bfloat16])
def test_transformer_expand_mse_equals_the_mse_of_the_expanded_tokens(n_points, dtype):
    """The noise loss from the tokens equals ``F.mse_loss`` of the expanded tokens, value and gradient: float64 to
    1e-12, float32 to 1e-6; bf16 tokens against a float32 target (as under autocast) to float32 rounding, the
    gradient (summed over each token's points in float32, then rounded once to bf16) within bf16 rounding."""
    torch.manual_seed(0)
    backbone = TransformerBackbone(_config("transformer", n_points=n_points))
    tokens = -(-n_points // backbone.patch)
    y0 = torch.randn(3, tokens, 5).to(dtype)
    target = torch.randn(3, n_points, 5, dtype=torch.float64 if dtype == torch.float64 else torch.float32)
    results = {}
    for mode in ("tokens", "points"):
        backbone.mse_by = mode
        y = y0.clone().requires_grad_(True)
        loss = backbone.expand_mse(y, target)
        loss.backward()
        results[mode] = (loss.detach(), y.grad)
    (loss, grad), (want_loss, want_grad) = results["tokens"], results["points"]
    assert loss.dtype == want_loss.dtype and grad.dtype == dtype
    tol = {torch.float64: 1e-12, torch.float32: 1e-6, torch.bfloat16: 1e-6}[dtype]
    torch.testing.assert_close(loss, want_loss, rtol=tol, atol=0.0)
    grad_tol = 1e-2 if dtype == torch.bfloat16 else tol
    torch.testing.assert_close(grad.double(), want_grad.double(), rtol=grad_tol, atol=grad_tol * 1e-3)
    backbone.mse_by = "tokens"
    with pytest.raises(ValueError, match="is not the tokens of target"):
        backbone.expand_mse(y0[:, 1:], target)
    backbone.mse_by = "sum"
    with pytest.raises(ValueError, match="mse_by must be 'tokens' or 'points'"):
        backbone.expand_mse(y0, target)


@pytest.mark.parametrize("backbone", ["mlp", "gnn"])
@pytest.mark.parametrize("hidden", [0, 16])
def test_additive_fusion_as_one_product_equals_the_sum_of_the_encoders(backbone, hidden, monkeypatch):
    """z = e0(M0) + ed(dM) as one product of the concatenated hidden features: float64, values and every
    gradient to 1e-12, with hidden layers and without (the encoders a single Linear each)."""
    config = _config(backbone, encoder_hidden=hidden)
    torch.manual_seed(0)
    fusion = build_model(config, torch.rand(config.n_points, 3)).fusion.double()
    m0, dm, _ = (x.double() for x in _batch(config))
    results = []
    for fused in (True, False):
        monkeypatch.setattr(AdditiveFusion, "fused", fused)
        fusion.zero_grad()
        z = fusion(m0, dm)
        (z * torch.linspace(-1, 1, z.numel(), dtype=torch.float64).view_as(z)).sum().backward()
        results.append((z.detach(), {k: p.grad.clone() for k, p in fusion.named_parameters()}))
    (z_fused, g_fused), (z_sum, g_sum) = results
    torch.testing.assert_close(z_fused, z_sum, rtol=1e-12, atol=1e-12)
    assert g_fused.keys() == g_sum.keys() and len(g_sum) == (4 if hidden == 0 else 8)
    for key in g_sum:
        torch.testing.assert_close(g_fused[key], g_sum[key], rtol=1e-12, atol=1e-12, msg=key)


def test_transformer_expand_by_broadcast_equals_repeat_interleave_with_its_gradient():
    backbone = TransformerBackbone(_config("transformer"))
    y0 = torch.randn(2, 18, 3, dtype=torch.float64)
    weights = torch.randn(2, 70, 3, dtype=torch.float64)
    results = []
    for mode in ("broadcast", "repeat_interleave"):
        backbone.expand_by = mode
        y = y0.clone().requires_grad_(True)
        out = backbone.expand(y)
        (out * weights).sum().backward()
        results.append((out.detach(), y.grad))
    for got, want in zip(*results, strict=True):
        assert torch.equal(got, want)


@pytest.mark.parametrize(("n_points", "kernel_size"), [(1038, 9), (1000, 9), (70, 3), (255, 5), (33, 9)])
def test_cnn_token_length_is_the_length_of_the_final_feature_map(n_points, kernel_size):
    config = _config("cnn", n_points=n_points, kernel_size=kernel_size, width=8)
    backbone = CNNBackbone(config).eval()
    _, t = backbone(torch.randn(1, n_points, config.width))
    assert t.shape[1] == cnn_token_length(n_points, kernel_size)


def test_cnn_interpolation_matrix_is_made_once_and_not_saved():
    config = _config("cnn")
    backbone = CNNBackbone(config)
    length = cnn_token_length(config.n_points, config.kernel_size)
    assert torch.equal(backbone.upsampling, linear_upsampling(length, config.n_points, dtype=torch.float64))
    assert "upsampling" not in backbone.state_dict()
    y = torch.randn(2, length, 4)
    torch.testing.assert_close(backbone.expand(y), linear_upsampling(length, config.n_points) @ y)
    shorter = torch.randn(2, length - 1, 4)  # another length: the matrix of that length, made for the call
    torch.testing.assert_close(backbone.expand(shorter), linear_upsampling(length - 1, config.n_points) @ shorter)


def test_flops_count_the_neighbour_sum_as_the_product_it_replaces(monkeypatch):
    config = _config("gnn", n_points=40)
    counts = {}
    for mode in ("grouped", "union", "embedding_bag", "gather_table", "gather"):
        monkeypatch.setattr(GATLayer, "aggregate", mode)
        counts[mode] = [flops_per_sample(config)] + [training_step_flops(config, b) for b in (4, 8, 12)]
    assert counts["grouped"] == counts["union"] == counts["embedding_bag"] == counts["gather_table"]
    assert counts["gather_table"] == counts["gather"]
    forward, step4, step8, step12 = counts["gather"]
    assert step12 - step8 == step8 - step4  # affine in the batch (the layers' weight folding is per step)
    assert 2 * 4 * forward < step8 - step4 < 4 * 4 * forward  # backward about twice the forward, plus the noise head

"""Gathers and sums over a fixed neighbour graph (the GNN backbone's k-NN graph of the material points).

A node i of the (N, k) graph ``neighbors`` has k neighbours nbr[i, j], itself first. Features are batched,
(B, N, C). :func:`gather_rows` gathers the neighbours' rows, optionally in another dtype; :func:`gather_neighbours`
gathers them too, with a backward that sums each node's incoming edge gradients over the graph's reverse table
(:class:`NeighbourTables`) instead of index-adding them; :func:`neighbour_sum` forms the attention-weighted sums
sum_j alpha_ij y_j without a gathered tensor. The tables are int32, made once per batch size on the CPU.
"""

from __future__ import annotations

from contextlib import nullcontext
from functools import partial
from typing import NamedTuple

import torch
import torch.nn.functional as F


def knn_graph(points: torch.Tensor, k: int) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, itself first.

    Args:
        points: (N, 3) positions.
        k: Neighbours per point (self included), k <= N.

    Returns:
        (N, k) int64 indices.
    """
    return torch.cdist(points, points).topk(k, dim=1, largest=False).indices


class _GatherRows(torch.autograd.Function):
    """``x.to(dtype).index_select(1, index)``, whose backward adds the gradient into a zero tensor of x's dtype.

    The same values and gradients as ``x.index_select(1, index).to(dtype)`` (a cast commutes with a gather; the
    backward of either casts the incoming gradient to x's dtype and index-adds it), without making the gathered
    tensor in x's dtype first: under bf16 autocast, a float32 gather k times the size of x that a matrix product
    would then cast.
    """

    @staticmethod
    def forward(ctx, x: torch.Tensor, index: torch.Tensor, dtype: torch.dtype) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.shape, ctx.in_dtype = x.shape, x.dtype
        return x.to(dtype).index_select(1, index)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (index,) = ctx.saved_tensors
        out = torch.zeros(ctx.shape, dtype=ctx.in_dtype, device=grad.device)
        return out.index_add_(1, index, grad.to(ctx.in_dtype)), None, None


def gather_rows(x: torch.Tensor, index: torch.Tensor, dtype: torch.dtype | None = None) -> torch.Tensor:
    """Rows ``index`` of x (B, N, C) along dim 1, as ``dtype`` (default x's): (B, len(index), C)."""
    if dtype is None or dtype == x.dtype:
        return x.index_select(1, index)
    return _GatherRows.apply(x, index, dtype)


class NeighbourTables(NamedTuple):
    """Index tables of a fixed neighbour graph (N, k) for one batch size B and H heads (:func:`neighbour_tables`),
    int32. Edge e = i k + j of node i points to its neighbour nbr[i, j]; the reverse bags group the edges by the
    node they point to, m.

    Attributes:
        edge_reverse: (B N k,) the rows b N k + e of a (B N k, C) per-edge tensor, grouped by bag (b, m).
        edge_offsets: (B N,) start of each bag (b, m) in ``edge_reverse``.
        edges: (B N k,) the neighbour of every edge as a row of a (B N, C) per-node tensor: b N + nbr[i, j].
        forward: (B N H, k) the rows b N + nbr[i, j] summed into each bag (b, i, h).
        reverse: (B N k H,) the rows (b N + i) H + h of a (B N H, C) tensor, for every edge (i, j) and head h,
            grouped by bag (b, m = nbr[i, j]).
        reverse_weight: (B N k H,) where each ``reverse`` entry's weight is in the (B N H k,) flat weights of the
            ``forward`` bags: ((b N + i) H + h) k + j.
        reverse_offsets: (B N,) start of each bag (b, m) in ``reverse``.
    """

    edge_reverse: torch.Tensor
    edge_offsets: torch.Tensor
    edges: torch.Tensor
    forward: torch.Tensor
    reverse: torch.Tensor
    reverse_weight: torch.Tensor
    reverse_offsets: torch.Tensor


def neighbour_tables(neighbors: torch.Tensor, batch: int, heads: int) -> NeighbourTables:
    """:class:`NeighbourTables` of ``neighbors`` (N, k) at ``batch`` and ``heads``, on the graph's device.

    Built on the CPU and copied: outside any CUDA-graph capture (the graph step's eager warm-up steps build
    them); on the meta device, tables of the right shapes.

    Raises:
        ValueError: An index out of [0, N), or tables of 2**31 entries or more.
        RuntimeError: Called during a CUDA-graph capture.
    """
    n, k = neighbors.shape
    if batch * n * k * heads >= 2**31:
        raise ValueError(f"neighbour_tables: {batch} x {n} x {k} x {heads} entries do not fit int32 indices")
    device = neighbors.device
    if device.type == "meta":
        empty = partial(torch.zeros, dtype=torch.int32, device=device)
        edges, nodes, entries = batch * n * k, batch * n, batch * n * k * heads
        shapes = ((edges,), (nodes,), (edges,), (nodes * heads, k), (entries,), (entries,), (nodes,))
        return NeighbourTables(*(empty(shape) for shape in shapes))
    if device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        raise RuntimeError("neighbour_tables: built during a CUDA-graph capture; run the step once eagerly first")
    nbr = neighbors.detach().to("cpu", torch.int64)
    if nbr.numel() and (int(nbr.min()) < 0 or int(nbr.max()) >= n):
        raise ValueError(f"neighbour_tables: neighbour indices must lie in [0, {n})")
    b = torch.arange(batch).view(batch, 1)
    target = nbr.reshape(-1)  # edge e = i k + j -> m
    order = torch.sort(target, stable=True).indices  # the edges grouped by the node they point to
    in_degree = torch.bincount(target, minlength=n)
    starts = torch.cumsum(in_degree, 0) - in_degree
    edge_reverse = b * (n * k) + order
    edge_offsets = b * (n * k) + starts
    edges = b * n + target
    forward = (b.view(batch, 1, 1, 1) * n + nbr.view(1, n, 1, k)).expand(batch, n, heads, k)
    i, j = (order // k).view(-1, 1), (order % k).view(-1, 1)
    h = torch.arange(heads).view(1, heads)
    reverse = b * (n * heads) + (i * heads + h).reshape(-1)  # per edge of m's group, every head
    reverse_weight = b * (n * heads * k) + ((i * heads + h) * k + j).reshape(-1)
    reverse_offsets = b * (n * k * heads) + starts * heads
    flat = (edge_reverse, edge_offsets, edges, forward, reverse, reverse_weight, reverse_offsets)
    shaped = [t.reshape(-1) for t in flat]
    shaped[3] = forward.reshape(batch * n * heads, k)
    return NeighbourTables(*(t.to(device=device, dtype=torch.int32) for t in shaped))


def _no_autocast(device: torch.device):
    """Autocast off on ``device`` (the embedding_bag sums run in the dtypes they are given)."""
    return torch.autocast(device.type, enabled=False) if device.type in ("cuda", "cpu") else nullcontext()


class _GatherRowsByTable(torch.autograd.Function):
    """:func:`gather_neighbours`: the gather of :func:`gather_rows`, whose backward sums over the reverse table."""

    @staticmethod
    def forward(ctx, x, index, tables, dtype):
        ctx.tables, ctx.shape, ctx.in_dtype = tables, x.shape, x.dtype
        return x.detach().to(dtype).index_select(1, index)

    @staticmethod
    def backward(ctx, grad):
        b, n, c = ctx.shape
        with _no_autocast(grad.device):
            rows = grad.contiguous().view(-1, c)  # (B N k, C), in the gather's dtype
            summed = F.embedding_bag(ctx.tables.edge_reverse, rows, ctx.tables.edge_offsets, mode="sum")
        return summed.view(b, n, c).to(ctx.in_dtype), None, None, None


def gather_neighbours(
    x: torch.Tensor, neighbors: torch.Tensor, tables: NeighbourTables, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """The neighbours' rows of x (B, N, C) as ``dtype`` (default x's): (B, N, k, C), ``x[:, neighbors]``.

    The values of :func:`gather_rows`; the backward sums each node's incoming edge gradients over the graph's
    reverse table (one ``F.embedding_bag`` sum: no atomics, and no float32 copy of the (B, N, k, C) gradient),
    in float32 and rounded once to ``dtype``, then cast to x's dtype, where index-adding sums the ``dtype`` edge
    gradients in x's dtype. ``tables``: :func:`neighbour_tables` of ``neighbors`` at x's batch size.
    """
    b, n, c = x.shape
    k = neighbors.shape[1]
    if tables.edge_offsets.shape != (b * n,) or tables.edge_reverse.shape != (b * n * k,):
        raise ValueError(
            f"gather_neighbours: x {tuple(x.shape)} and neighbors {tuple(neighbors.shape)} do not match tables of "
            f"{tables.edge_offsets.shape[0]} bags and {tables.edge_reverse.shape[0]} edges"
        )
    index = neighbors.reshape(-1)
    return _GatherRowsByTable.apply(x, index, tables, x.dtype if dtype is None else dtype).view(b, n, k, c)


class _NeighbourSum(torch.autograd.Function):
    """:func:`neighbour_sum`: the sums as ``F.embedding_bag`` over the fixed graph's tables."""

    @staticmethod
    def forward(ctx, y, alpha, tables, dtype):
        b, n, c = y.shape
        k, heads = alpha.shape[2], alpha.shape[3]
        with _no_autocast(y.device):
            rows = y.detach().to(dtype).reshape(b * n, c)
            weights = alpha.detach().to(dtype).transpose(2, 3).reshape(b * n * heads, k)
            pooled = F.embedding_bag(tables.forward, rows, mode="sum", per_sample_weights=weights)
        ctx.save_for_backward(rows, weights)
        ctx.tables, ctx.shape, ctx.dtypes = tables, (b, n, c, k, heads), (y.dtype, alpha.dtype)
        return pooled.view(b, n, heads, c)

    @staticmethod
    def backward(ctx, grad):
        rows, weights = ctx.saved_tensors
        tables, (b, n, c, k, heads) = ctx.tables, ctx.shape
        grad_y = grad_alpha = None
        with _no_autocast(rows.device):
            g = grad.to(rows.dtype).reshape(b * n * heads, c)
            if ctx.needs_input_grad[0]:  # d y[b, m] = sum over (i, j, h) with nbr[i, j] = m of alpha g[b, i, h]
                reverse_weights = weights.reshape(-1).index_select(0, tables.reverse_weight)
                grad_y = F.embedding_bag(
                    tables.reverse, g, tables.reverse_offsets, mode="sum", per_sample_weights=reverse_weights
                )
                grad_y = grad_y.view(b, n, c).to(ctx.dtypes[0])
            if ctx.needs_input_grad[1]:  # d alpha[b, i, j, h] = g[b, i, h] . y[b, nbr[i, j]]
                neighbours = rows.index_select(0, tables.edges).view(b * n, k, c)
                grad_w = torch.bmm(g.view(b * n, heads, c), neighbours.transpose(1, 2))  # (B N, H, k)
                grad_alpha = grad_w.view(b, n, heads, k).transpose(2, 3).to(ctx.dtypes[1])
        return grad_y, grad_alpha, None, None


def neighbour_sum(
    y: torch.Tensor, alpha: torch.Tensor, tables: NeighbourTables, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """``pooled[b, i, h] = sum_j alpha[b, i, j, h] y[b, nbr[i, j]]`` for y (B, N, C), alpha (B, N, k, H): (B, N, H, C).

    The values of gathering the neighbours, (B, N, k, C), and multiplying by alpha, without making that tensor
    in the forward pass: one ``F.embedding_bag`` weighted sum over the (B N, C) rows of y per bag (b, i, h). The
    backward sums the incoming gradient into y over the graph's reverse table (a second ``embedding_bag``: no
    atomics) and forms alpha's gradient from the gathered neighbours (one batched product, as the gathering path
    does). Both inputs are cast to ``dtype`` (default y's), the sums accumulate in float32 at least and are
    rounded to ``dtype``; the gradients come in the inputs' dtypes. ``tables``: :func:`neighbour_tables`.
    """
    if dtype is None:
        dtype = y.dtype
    b, n, _ = y.shape
    if alpha.shape[:2] != (b, n) or tables.forward.shape != (b * n * alpha.shape[3], alpha.shape[2]):
        raise ValueError(
            f"neighbour_sum: y {tuple(y.shape)} and alpha {tuple(alpha.shape)} do not match tables made for "
            f"{tables.forward.shape[0]} bags of {tables.forward.shape[1]} neighbours"
        )
    return _NeighbourSum.apply(y, alpha, tables, dtype)


def _bits_dtype(row_bytes: int) -> torch.dtype:
    """The widest integer dtype whose size divides ``row_bytes``: rows viewed as it are copied in fewer, wider
    elements."""
    for dtype in (torch.int64, torch.int32, torch.int16):
        if row_bytes % dtype.itemsize == 0:
            return dtype
    return torch.uint8


def gather_bits(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``x.index_select(1, index)`` for a contiguous x (B, N, C), copied as the widest integer dtype that tiles a
    row (bf16 rows of 128 as 32 int64): the same bits in a quarter of the elements to index. No gradient."""
    b, n, c = x.shape
    bits = _bits_dtype(c * x.element_size())
    return x.view(bits).index_select(1, index).view(x.dtype).view(b, index.numel(), c)


def group_size(rows: int, group: int) -> int:
    """The largest power of two <= ``group`` that divides ``rows`` (1 at least)."""
    size = 1
    while size * 2 <= group and rows % (size * 2) == 0:
        size *= 2
    return size


class _GroupedNeighbourSum(torch.autograd.Function):
    """:func:`grouped_neighbour_sum`."""

    @staticmethod
    def forward(ctx, y, alpha, neighbors, tables, dtype, group):
        b, n, c = y.shape
        heads, k = alpha.shape[2], alpha.shape[3]
        r = group_size(b * n, group)
        x = b * n // r
        with _no_autocast(y.device):
            rows = y.detach().to(dtype).contiguous()
            neighbours = gather_bits(rows, neighbors.reshape(-1)).view(x, r * k, c)  # (B N / R, R k, C)
            blocks = rows.new_zeros(x, r, heads, r, k)  # block-diagonal: group member i's alpha^T at (i, i)
            blocks.diagonal(0, 1, 3).copy_(alpha.detach().to(dtype).reshape(x, r, heads, k).permute(0, 2, 3, 1))
            blocks = blocks.view(x, r * heads, r * k)
            pooled = torch.bmm(blocks, neighbours)  # (B N / R, R H, C)
        ctx.save_for_backward(neighbours, blocks)
        ctx.tables, ctx.shape, ctx.dtypes = tables, (b, n, c, heads, k, r), (y.dtype, alpha.dtype)
        return pooled.view(b, n, heads, c)

    @staticmethod
    def backward(ctx, grad):
        neighbours, blocks = ctx.saved_tensors
        b, n, c, heads, k, r = ctx.shape
        x = b * n // r
        grad_y = grad_alpha = None
        with _no_autocast(grad.device):
            g = grad.to(blocks.dtype).contiguous().view(x, r * heads, c)
            if ctx.needs_input_grad[1]:  # d alpha[i, h, j] = g[i, h] . y[nbr[i, j]]: the diagonal blocks
                full = torch.bmm(g, neighbours.transpose(1, 2)).view(x, r, heads, r, k)
                grad_alpha = full.diagonal(0, 1, 3).permute(0, 3, 1, 2).reshape(b, n, heads, k).to(ctx.dtypes[1])
            if ctx.needs_input_grad[0]:  # d y[m] = sum over the edges (i, j) into m of sum_h alpha[i, h, j] g[i, h]
                edges = torch.bmm(blocks.transpose(1, 2), g).view(-1, c)  # (B N k, C), edge e = (b N + i) k + j
                summed = F.embedding_bag(ctx.tables.edge_reverse, edges, ctx.tables.edge_offsets, mode="sum")
                grad_y = summed.view(b, n, c).to(ctx.dtypes[0])
        return grad_y, grad_alpha, None, None, None, None


def grouped_neighbour_sum(
    y: torch.Tensor,
    alpha: torch.Tensor,
    neighbors: torch.Tensor,
    tables: NeighbourTables | None,
    dtype: torch.dtype | None = None,
    group: int = 8,
) -> torch.Tensor:
    """``pooled[b, i, h] = sum_j alpha[b, i, h, j] y[b, nbr[i, j]]`` for y (B, N, C), alpha (B, N, H, k) (heads
    before neighbours): (B, N, H, C), as a few large batched products instead of one tiny one per node.

    Per node the sum is a (H x k) @ (k x C) product, too small for a GPU's matrix kernels: one (4 x 16) @ (16 x 128)
    product per node runs as a million thread blocks of mostly empty tiles. Here ``group`` consecutive nodes
    (of the flattened B N; a power of two dividing B N, see :func:`group_size`) form one product of their
    block-diagonal (R H x R k) matrix of alpha with their (R k x C) gathered neighbours: the same sums (the other
    blocks are exact zeros), R times the multiply-adds, R times fewer and R times larger products. The
    neighbours are gathered as wide integers (:func:`gather_bits`), in ``dtype`` (default y's; the products
    accumulate in float32 at least and round to ``dtype``, as autocast's product does).

    The backward forms alpha's gradient as the diagonal blocks of one batched product, the neighbours' gradients
    as another, and sums those into y over the graph's reverse table (``F.embedding_bag``: no atomics).
    ``tables``: :func:`neighbour_tables` of ``neighbors`` at y's batch size (needed for y's gradient only).
    """
    if dtype is None:
        dtype = y.dtype
    b, n, _ = y.shape
    k = neighbors.shape[1]
    if alpha.shape[:2] != (b, n) or alpha.shape[3] != k:
        raise ValueError(
            f"grouped_neighbour_sum: alpha {tuple(alpha.shape)} is not (B, N, H, k) for y {tuple(y.shape)} and "
            f"neighbors {tuple(neighbors.shape)}"
        )
    if tables is not None and tables.edge_reverse.shape != (b * n * k,):
        raise ValueError(
            f"grouped_neighbour_sum: y {tuple(y.shape)} and neighbors {tuple(neighbors.shape)} do not match tables "
            f"of {tables.edge_reverse.shape[0]} edges"
        )
    if tables is None and torch.is_grad_enabled() and y.requires_grad:
        raise ValueError("grouped_neighbour_sum: y's gradient needs the graph's tables (neighbour_tables)")
    return _GroupedNeighbourSum.apply(y, alpha, neighbors, tables, dtype, group)


def morton_order(points: torch.Tensor, bits: int = 10) -> torch.Tensor:
    """A permutation (N,) int64 that lists ``points`` (N, 3) along a Z-order (Morton) curve of their bounding box:
    consecutive entries are near each other in space."""
    p = points.detach().to("cpu", torch.float64)
    low, span = p.min(0).values, (p.max(0).values - p.min(0).values).clamp_min(1e-12)
    q = ((p - low) / span * (2**bits - 1)).round().long()
    code = torch.zeros(len(p), dtype=torch.int64)
    for bit in range(bits):
        for axis in range(3):
            code |= ((q[:, axis] >> bit) & 1) << (3 * bit + axis)
    return torch.sort(code, stable=True).indices.to(points.device)


class UnionTables(NamedTuple):
    """Index tables of :func:`union_neighbour_sum` for a graph (N, k), batch B, H heads and groups of R nodes
    (:func:`union_tables`). The B N nodes, flattened, form X = B N / R groups of R consecutive nodes; a group's
    union lists the distinct rows (b N + m) its members' neighbours are, padded with its first row to U rows (the
    largest union, rounded up to a multiple of 8).

    Attributes:
        union: (X U,) int32 the union rows of every group.
        positions: (B N H k,) int64 where alpha[b, i, h, j] goes in the groups' (X, R H, U) matrices.
        reverse: (S,) int32 the union slots x U + u that are a real row, grouped by that row (bag b N + m).
        reverse_offsets: (B N,) int32 start of each bag in ``reverse``.
        group: R.
    """

    union: torch.Tensor
    positions: torch.Tensor
    reverse: torch.Tensor
    reverse_offsets: torch.Tensor
    group: int


def union_tables(neighbors: torch.Tensor, batch: int, heads: int, group: int = 16) -> UnionTables:
    """:class:`UnionTables` of ``neighbors`` (N, k) at ``batch``, ``heads`` and groups of R = :func:`group_size`
    (B N, ``group``) nodes, built on the CPU and copied to the graph's device (outside any CUDA-graph capture).

    Raises:
        ValueError: An index out of [0, N), or tables too large for their index dtypes.
        RuntimeError: Called during a CUDA-graph capture.
    """
    n, k = neighbors.shape
    device = neighbors.device
    if device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        raise RuntimeError("union_tables: built during a CUDA-graph capture; run the step once eagerly first")
    nbr = neighbors.detach().to("cpu", torch.int64)
    if nbr.numel() and (int(nbr.min()) < 0 or int(nbr.max()) >= n):
        raise ValueError(f"union_tables: neighbour indices must lie in [0, {n})")
    r = group_size(batch * n, group)
    x = batch * n // r
    rows = (torch.arange(batch).view(batch, 1, 1) * n + nbr.unsqueeze(0)).view(x, r * k)  # global rows b N + m
    ordered, order = rows.sort(dim=1)
    new = torch.ones_like(ordered, dtype=torch.bool)
    new[:, 1:] = ordered[:, 1:] != ordered[:, :-1]
    slot_sorted = new.cumsum(1) - 1  # each entry's place in its group's union
    sizes = new.sum(1)
    u = -(-int(sizes.max()) // 8) * 8  # the largest union, rounded up to 8 rows: 16-byte aligned bf16 products
    if batch * n * heads * u >= 2**62 or x * u >= 2**31:
        raise ValueError(f"union_tables: {x} groups of unions of {u} rows do not fit the index dtypes")
    union = ordered[:, :1].expand(x, u).clone().scatter_(1, slot_sorted, ordered)  # padded with the first row
    slot = torch.empty_like(slot_sorted).scatter_(1, order, slot_sorted).view(batch * n, 1, k)
    node_head = torch.arange(batch * n).view(-1, 1, 1) * heads + torch.arange(heads).view(1, heads, 1)
    positions = (node_head * u + slot).reshape(-1)  # (b N + i, h, j) -> row (i mod R) H + h, column slot
    real = torch.arange(u).view(1, u) < sizes.view(x, 1)
    slots = torch.arange(x * u).view(x, u)[real]
    targets = union[real]
    by_target = torch.sort(targets, stable=True).indices
    counts = torch.bincount(targets, minlength=batch * n)
    offsets = torch.cumsum(counts, 0) - counts
    as_int = partial(torch.Tensor.to, device=device, dtype=torch.int32)
    return UnionTables(as_int(union.reshape(-1)), positions.to(device), as_int(slots[by_target]), as_int(offsets), r)


class _UnionNeighbourSum(torch.autograd.Function):
    """:func:`union_neighbour_sum`."""

    @staticmethod
    def forward(ctx, y, alpha, tables, dtype):
        b, n, c = y.shape
        heads, k = alpha.shape[2], alpha.shape[3]
        r = tables.group
        x = b * n // r
        u = tables.union.numel() // x
        with _no_autocast(y.device):
            rows = y.detach().to(dtype).contiguous().view(b * n, c)
            bits = _bits_dtype(c * rows.element_size())
            union = rows.view(bits).index_select(0, tables.union).view(dtype).view(x, u, c)
            blocks = rows.new_zeros(x * r * heads * u)
            blocks.index_copy_(0, tables.positions, alpha.detach().to(dtype).reshape(-1))
            blocks = blocks.view(x, r * heads, u)
            pooled = torch.bmm(blocks, union)  # (B N / R, R H, C): the nodes in order
        ctx.save_for_backward(union, blocks)
        ctx.tables, ctx.shape, ctx.dtypes = tables, (b, n, c, heads, k), (y.dtype, alpha.dtype)
        return pooled.view(b, n, heads, c)

    @staticmethod
    def backward(ctx, grad):
        union, blocks = ctx.saved_tensors
        tables, (b, n, c, heads, k) = ctx.tables, ctx.shape
        x, rh = blocks.shape[0], blocks.shape[1]
        grad_y = grad_alpha = None
        with _no_autocast(grad.device):
            g = grad.to(blocks.dtype).contiguous().view(x, rh, c)
            if ctx.needs_input_grad[1]:  # d alpha[i, h, j] = g[i, h] . y[nbr[i, j]]: the entries alpha was put in
                full = torch.bmm(g, union.transpose(1, 2)).view(-1)
                grad_alpha = full.index_select(0, tables.positions).view(b, n, heads, k).to(ctx.dtypes[1])
            if ctx.needs_input_grad[0]:  # d y[m] = sum over the union slots holding m of their gradient rows
                slots = torch.bmm(blocks.transpose(1, 2), g).view(-1, c)  # (B N / R U, C)
                summed = F.embedding_bag(tables.reverse, slots, tables.reverse_offsets, mode="sum")
                grad_y = summed.view(b, n, c).to(ctx.dtypes[0])
        return grad_y, grad_alpha, None, None


def union_neighbour_sum(
    y: torch.Tensor, alpha: torch.Tensor, tables: UnionTables, dtype: torch.dtype | None = None
) -> torch.Tensor:
    """``pooled[b, i, h] = sum_j alpha[b, i, h, j] y[b, nbr[i, j]]`` for y (B, N, C), alpha (B, N, H, k): (B, N, H, C),
    as :func:`grouped_neighbour_sum` forms it, but each group of R consecutive nodes gathers the union of its
    members' neighbours once (U rows, U <= R k) and multiplies it by its (R H x U) matrix of alpha (zeros where a
    member does not neighbour a row). Where consecutive nodes are near each other (:func:`morton_order`), U is a
    fraction of R k: 16 nodes of a 16-NN graph of random points in Z-order share ~76 of their 256 neighbours
    (padded to the largest union, ~106), so the gathered rows and the neighbours' gradients shrink by that much.

    The backward forms alpha's gradient from one batched product (read at alpha's entries), the union rows'
    gradients from another, and sums those into y over the union table's reverse (``F.embedding_bag``, no
    atomics). ``dtype``: as :func:`grouped_neighbour_sum`. ``tables``: :func:`union_tables` of the graph at y's
    batch size and alpha's heads.
    """
    if dtype is None:
        dtype = y.dtype
    b, n, _ = y.shape
    if alpha.shape[:2] != (b, n) or tables.positions.numel() != alpha.numel():
        raise ValueError(
            f"union_neighbour_sum: y {tuple(y.shape)} and alpha {tuple(alpha.shape)} do not match tables of "
            f"{tables.positions.numel()} entries"
        )
    return _UnionNeighbourSum.apply(y, alpha, tables, dtype)


class _PermuteNodes(torch.autograd.Function):
    """:func:`permute_nodes`."""

    @staticmethod
    def forward(ctx, x, order, inverse):
        ctx.save_for_backward(inverse)
        return gather_bits(x.detach().contiguous(), order)

    @staticmethod
    def backward(ctx, grad):
        (inverse,) = ctx.saved_tensors
        return gather_bits(grad.contiguous(), inverse), None, None


def permute_nodes(x: torch.Tensor, order: torch.Tensor, inverse: torch.Tensor) -> torch.Tensor:
    """``x[:, order]`` for x (B, N, C) and a permutation ``order`` (N,) with ``inverse[order] = arange(N)``: exact
    copies both ways (the backward gathers by ``inverse``, no index-add)."""
    return _PermuteNodes.apply(x, order, inverse)


class PermutedGraph(NamedTuple):
    """A graph renumbered along ``order`` (:func:`permuted_graph`), with its tables at one batch size.

    Attributes:
        order: (N,) int64 old node of every new node.
        inverse: (N,) int64 new node of every old node.
        neighbors: (N, k) the neighbours in the new numbering (new node i's are ``inverse[nbr[order[i]]]``).
        tables: :func:`neighbour_tables` of the renumbered graph.
        unions: :func:`union_tables` of the renumbered graph.
    """

    order: torch.Tensor
    inverse: torch.Tensor
    neighbors: torch.Tensor
    tables: NeighbourTables
    unions: UnionTables


def permuted_graph(
    neighbors: torch.Tensor, order: torch.Tensor, batch: int, heads: int, group: int = 16
) -> PermutedGraph:
    """``neighbors`` (N, k) renumbered along the permutation ``order`` (e.g. :func:`morton_order` of the points),
    with its :func:`neighbour_tables` and :func:`union_tables` at ``batch``, ``heads`` and ``group``."""
    n = neighbors.shape[0]
    if order.shape != (n,) or not torch.equal(torch.sort(order.cpu()).values, torch.arange(n)):
        raise ValueError(f"permuted_graph: order must be a permutation of the {n} nodes")
    order = order.to(neighbors.device, torch.int64)
    inverse = torch.empty_like(order)
    inverse[order] = torch.arange(n, device=order.device)
    renumbered = inverse[neighbors[order]]
    tables = neighbour_tables(renumbered, batch, heads)
    return PermutedGraph(order, inverse, renumbered, tables, union_tables(renumbered, batch, heads, group))

"""Backbones: fused (noisy) morphology features -> a pooled feature for the dq head and token features for the
noise head.

Every backbone is built as ``cls(config, reference_points)`` and exposes:

- ``per_point``: whether it consumes per-point features (B, N, C) (``True``) or one vector (B, C) (``False``),
  C = ``config.width``;
- ``out_dim``: size of the pooled feature g (B, out_dim) read by the dq head;
- ``token_dim``: size of the token features t read by the noise head: (B, token_dim) for the MLP, (B, T, token_dim)
  for the per-point backbones, T <= N tokens;
- ``expand(y)``: a per-token quantity (B, T, c) brought to the N points, (B, N, c) (the identity where the tokens
  are the points). The noise head, a Linear layer, runs on the T tokens and its output is expanded to predict the
  noise injected on every input feature: the same values as expanding t first, since every expansion here
  reproduces or linearly interpolates tokens with weights summing to 1, at T/N of the head's cost.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, ClassVar

import torch
import torch.nn.functional as F
from torch import nn

from mgwarp.model.neighbours import (
    NeighbourTables,
    PermutedGraph,
    UnionTables,
    gather_neighbours,
    gather_rows,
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

if TYPE_CHECKING:
    from mgwarp.model.config import ModelConfig


class ResidualBlock(nn.Module):
    """Pre-norm residual MLP block: x + Linear(GELU(Linear(LayerNorm(x)))); 2 W^2 + 4 W parameters."""

    def __init__(self, dim: int, dropout: float) -> None:
        super().__init__()
        self.norm = nn.LayerNorm(dim)
        self.fc1, self.fc2 = nn.Linear(dim, dim), nn.Linear(dim, dim)
        self.drop = nn.Dropout(dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.fc2(self.drop(F.gelu(self.fc1(self.norm(x)))))


class MLPBackbone(nn.Module):
    """Residual MLP (``depth`` x :class:`ResidualBlock` of ``width``, then LayerNorm), or, when
    ``config.hidden_dims`` is set, a plain MLP Linear -> GELU -> Dropout through those widths. g = t."""

    per_point: ClassVar[bool] = False

    def __init__(self, config: ModelConfig, reference_points: torch.Tensor | None = None) -> None:
        super().__init__()
        if config.hidden_dims:
            dims = (config.width, *config.hidden_dims)
            layers: list[nn.Module] = []
            for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
                layers += [nn.Linear(d_in, d_out), nn.GELU(), nn.Dropout(config.dropout)]
            self.net = nn.Sequential(*layers)
        else:
            blocks = [ResidualBlock(config.width, config.dropout) for _ in range(config.depth)]
            self.net = nn.Sequential(*blocks, nn.LayerNorm(config.width))
        self.out_dim = self.token_dim = (config.hidden_dims or (config.width,))[-1]

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, C) -> g (B, out_dim), t (B, token_dim)."""
        g = self.net(z)
        return g, g

    def expand(self, y: torch.Tensor) -> torch.Tensor:
        """The identity: t is the feature vector itself."""
        return y


class BasicBlock1d(nn.Module):
    """ResNet basic block with 1-D convolutions: two k-tap conv + BatchNorm, projection shortcut when needed."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int, stride: int) -> None:
        super().__init__()
        pad = kernel_size // 2
        self.conv1 = nn.Conv1d(c_in, c_out, kernel_size, stride, pad, bias=False)
        self.bn1 = nn.BatchNorm1d(c_out)
        self.conv2 = nn.Conv1d(c_out, c_out, kernel_size, 1, pad, bias=False)
        self.bn2 = nn.BatchNorm1d(c_out)
        self.shortcut = nn.Identity()
        if stride != 1 or c_in != c_out:
            self.shortcut = nn.Sequential(nn.Conv1d(c_in, c_out, 1, stride, bias=False), nn.BatchNorm1d(c_out))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        y = self.bn2(self.conv2(F.relu(self.bn1(self.conv1(x)))))
        return F.relu(y + self.shortcut(x))


def linear_upsampling(
    length_in: int,
    length_out: int,
    device: torch.device | str | None = None,
    dtype: torch.dtype = torch.float32,
) -> torch.Tensor:
    """The matrix of linear interpolation from ``length_in`` to ``length_out`` samples, (length_out, length_in).

    ``A @ x`` for x (..., length_in, C) equals ``F.interpolate`` (mode ``linear``, ``align_corners=False``) of
    x along that axis: each row holds the two weights (summing to 1) of the output sample's neighbours. The
    weights are computed in float64 and returned as ``dtype``.
    """
    eye = torch.eye(length_in, device=device, dtype=torch.float64).unsqueeze(0)  # (1, L_in channels, L_in)
    return F.interpolate(eye, size=length_out, mode="linear", align_corners=False)[0].T.to(dtype)


def cnn_token_length(n_points: int, kernel_size: int) -> int:
    """L', the length of :class:`CNNBackbone`'s final feature map for a sequence of ``n_points``: the stem's
    stride-2 convolution (7 taps, padding 3) and max pooling (3, stride 2, padding 1), then the stride-2 first
    block of stages 2-4 (``kernel_size`` taps, padding ``kernel_size // 2``)."""
    length = (n_points + 2 * 3 - 7) // 2 + 1
    length = (length + 2 * 1 - 3) // 2 + 1
    for _ in range(3):
        length = (length + 2 * (kernel_size // 2) - kernel_size) // 2 + 1
    return length


def _conv_2d(x: torch.Tensor, conv: nn.Conv1d) -> torch.Tensor:
    """``conv`` on (B, C, 1, L) as a 2-D convolution of height 1 (the weight viewed as (C_out, C_in, 1, k))."""
    weight = conv.weight.unsqueeze(2).contiguous(memory_format=torch.channels_last)
    return F.conv2d(x, weight, conv.bias, (1, conv.stride[0]), (0, conv.padding[0]), (1, conv.dilation[0]))


def _batch_norm_2d(x: torch.Tensor, bn: nn.BatchNorm1d) -> torch.Tensor:
    """``bn`` on (B, C, 1, L) (BatchNorm1d refuses 4-D input): the same statistics, running averages and counter."""
    if bn.momentum is None or not bn.track_running_stats:
        raise ValueError("_batch_norm_2d runs BatchNorm1d layers with a momentum and running statistics")
    if bn.training:
        bn.num_batches_tracked.add_(1)
    return F.batch_norm(x, bn.running_mean, bn.running_var, bn.weight, bn.bias, bn.training, bn.momentum, bn.eps)


class CNNBackbone(nn.Module):
    """ResNet-18-style 1-D CNN over the material-point sequence (channels = features, length = N).

    Stem Conv1d(C, w, 7, stride 2) + BN + ReLU + MaxPool(3, 2); four stages of ``depth`` basic blocks with
    w, 2w, 4w, 8w channels (stride 2 at the start of stages 2-4); global average pooling. With w = 64,
    depth = 2 and k = 9 taps (as many as ResNet-18's 3x3 kernels) this has ~11.2M parameters. t is the final
    feature map, (B, L', 8w) with L' ~ N/32; :meth:`expand` interpolates it linearly back to length N.

    The interpolation is a product with its (N, L') matrix (:func:`linear_upsampling`, made once at
    construction as the buffer ``upsampling``, float64, not saved with the model): on CUDA,
    ``F.interpolate``'s linear 1-D kernels run one thread per output sample that loops over batch x channels,
    and the backward adds with atomics, which made them most of a training step at N = 1038, batch 256 and 512
    channels. ``upsample = "interpolate"`` (an attribute, not a setting: the results are the same) runs
    ``F.interpolate`` for comparison.

    ``layout = "channels_last"`` (the default) runs the network as 2-D convolutions of height 1 on channels-last
    tensors, (B, C, 1, L) stored as (B, L, C): the layout of the input z and of t, and the one cuDNN's
    tensor-core kernels read without transposing. ``layout = "ncl"`` (an attribute, for comparison; the same
    parameters and results) runs the Conv1d modules on (B, C, L) tensors.
    """

    per_point: ClassVar[bool] = True
    #: How t is brought back to length N: ``"matmul"`` or ``"interpolate"`` (the same values).
    upsample: str = "matmul"
    #: Memory layout of the convolutions: ``"channels_last"`` or ``"ncl"`` (Conv1d; the same values).
    layout: str = "channels_last"

    def __init__(self, config: ModelConfig, reference_points: torch.Tensor | None = None) -> None:
        super().__init__()
        w = config.width
        self.stem = nn.Sequential(
            nn.Conv1d(w, w, 7, 2, 3, bias=False), nn.BatchNorm1d(w), nn.ReLU(), nn.MaxPool1d(3, 2, 1)
        )
        blocks, c_in = [], w
        for stage, c_out in enumerate((w, 2 * w, 4 * w, 8 * w)):
            for i in range(config.depth):
                blocks.append(BasicBlock1d(c_in, c_out, config.kernel_size, 2 if stage > 0 and i == 0 else 1))
                c_in = c_out
        self.blocks = nn.Sequential(*blocks)
        self.drop = nn.Dropout(config.dropout)
        self.out_dim = self.token_dim = 8 * w
        self.n_points = config.n_points
        # the (N, L') interpolation matrix, made once (float64; cast to t's dtype by expand); not saved with the model
        length = cnn_token_length(config.n_points, config.kernel_size)
        self.register_buffer("upsampling", linear_upsampling(length, config.n_points, dtype=torch.float64), False)

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, C) -> g (B, 8w), t (B, L', 8w)."""
        if self.layout == "channels_last":
            f = self._channels_last(z.transpose(1, 2).unsqueeze(2))  # (B, C, 1, N), stored (B, N, C)
            f = f.squeeze(2)
        elif self.layout == "ncl":
            f = self.blocks(self.stem(z.transpose(1, 2)))  # (B, 8w, L' ~ N/32)
        else:
            raise ValueError(f"CNNBackbone.layout must be 'ncl' or 'channels_last', got {self.layout!r}")
        return self.drop(f.mean(dim=-1)), f.transpose(1, 2)

    def _channels_last(self, x: torch.Tensor) -> torch.Tensor:
        """The stem and blocks on (B, C, 1, L) channels-last tensors, with the Conv1d and BatchNorm1d parameters."""
        x = x.contiguous(memory_format=torch.channels_last)
        conv, bn, _, pool = self.stem
        x = F.relu(_batch_norm_2d(_conv_2d(x, conv), bn))
        x = F.max_pool2d(x, (1, pool.kernel_size), (1, pool.stride), (0, pool.padding))
        for block in self.blocks:
            y = F.relu(_batch_norm_2d(_conv_2d(x, block.conv1), block.bn1))
            y = _batch_norm_2d(_conv_2d(y, block.conv2), block.bn2)
            shortcut = x
            if not isinstance(block.shortcut, nn.Identity):
                shortcut = _batch_norm_2d(_conv_2d(x, block.shortcut[0]), block.shortcut[1])
            x = F.relu(y + shortcut)
        return x

    def expand(self, y: torch.Tensor) -> torch.Tensor:
        """(B, L', c) -> (B, N, c): linear interpolation along the sequence (``F.interpolate``, half-pixel)."""
        n = self.n_points
        if self.upsample == "interpolate":
            return F.interpolate(y.transpose(1, 2), size=n, mode="linear", align_corners=False).transpose(1, 2)
        if self.upsample == "matmul":
            matrix = self.upsampling
            if matrix.shape != (n, y.shape[1]):  # a sequence of another length than the config's N gives
                matrix = linear_upsampling(y.shape[1], n, y.device, torch.float64)
            return torch.matmul(matrix.to(y.dtype), y)  # (N, L') @ (B, L', c)
        raise ValueError(f"CNNBackbone.upsample must be 'matmul' or 'interpolate', got {self.upsample!r}")


class TransformerBlock(nn.Module):
    """Pre-norm transformer encoder layer: multi-head self-attention and a 4x GELU MLP, 12 D^2 + 13 D params.

    q, k and v are views of the one qkv projection. ``split = "unbind"`` (the default) takes them by unbinding its
    (B, T, 3, H, d) view, so that their gradients are stacked straight into that layout (one copy);
    ``split = "permute"`` (an attribute, for comparison; the same values) permutes it to (3, B, H, T, d), whose
    backward stacks the gradients in that order and copies them once more into qkv's layout.
    """

    #: How q, k, v are taken from the qkv projection: ``"unbind"`` or ``"permute"`` (the same values).
    split: str = "unbind"

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.qkv, self.proj = nn.Linear(dim, 3 * dim), nn.Linear(dim, dim)
        self.mlp = nn.Sequential(nn.Linear(dim, 4 * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(4 * dim, dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, t, c = x.shape
        qkv = self.qkv(self.norm1(x)).view(b, t, 3, self.heads, c // self.heads)
        if self.split == "unbind":  # (B, H, T, d) views; their gradients stacked straight into qkv's layout
            q, k, v = (part.transpose(1, 2) for part in qkv.unbind(2))
        elif self.split == "permute":
            q, k, v = qkv.permute(2, 0, 3, 1, 4)
        else:
            raise ValueError(f"TransformerBlock.split must be 'unbind' or 'permute', got {self.split!r}")
        a = F.scaled_dot_product_attention(q, k, v, dropout_p=self.dropout if self.training else 0.0)
        x = x + self.proj(a.transpose(1, 2).reshape(b, t, c))
        return x + self.mlp(self.norm2(x))


class TransformerBackbone(nn.Module):
    """Transformer encoder over tokens of ``patch_size`` consecutive material points.

    Per-point features (B, N, C) are zero-padded to a multiple of P = ``patch_size``, grouped into T = ceil(N/P)
    tokens, embedded by Linear(P*C, D) plus a learned position embedding (the MP order is fixed, so a token's
    index identifies its body region), passed through ``depth`` :class:`TransformerBlock` and a LayerNorm, and
    mean-pooled into g. t holds the T tokens; :meth:`expand` repeats every token for its P points.

    Under autocast z is cast to the compute dtype before it is padded (``pad_in_compute_dtype``, an attribute):
    the padding then copies bf16, not float32, and the embedding's product casts nothing.

    :meth:`expand` repeats by broadcasting (a copy whose backward sums over the P copies);
    ``expand_by = "repeat_interleave"`` (an attribute, for comparison; the same values and gradients) runs
    ``Tensor.repeat_interleave``, an index gather whose backward adds with atomics.
    """

    per_point: ClassVar[bool] = True
    #: How :meth:`expand` repeats the tokens: ``"broadcast"`` or ``"repeat_interleave"`` (the same values).
    expand_by: str = "broadcast"
    #: Under autocast, cast z to the compute dtype before padding it (True) or pad z and let the embedding's
    #: product cast the padded copy (False); the same values.
    pad_in_compute_dtype: bool = True
    #: How :meth:`expand_mse` forms the noise loss: ``"tokens"`` or ``"points"`` (the same values).
    mse_by: str = "tokens"

    def __init__(self, config: ModelConfig, reference_points: torch.Tensor | None = None) -> None:
        super().__init__()
        self.patch = config.patch_size
        self.embed = nn.Linear(self.patch * config.width, config.width)
        self.pos = nn.Parameter(0.02 * torch.randn(math.ceil(config.n_points / self.patch), config.width))
        blocks = [TransformerBlock(config.width, config.heads, config.dropout) for _ in range(config.depth)]
        self.blocks = nn.Sequential(*blocks)
        self.norm = nn.LayerNorm(config.width)
        self.out_dim = self.token_dim = config.width
        self.n_points = config.n_points

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, C) -> g (B, D), t (B, T, D)."""
        b, n, c = z.shape
        kind = z.device.type
        if self.pad_in_compute_dtype and kind in ("cuda", "cpu") and torch.is_autocast_enabled(kind):
            z = z.to(torch.get_autocast_dtype(kind))  # the embedding's cast, made before the padding's copy
        x = F.pad(z, (0, 0, 0, -n % self.patch)).reshape(b, -1, self.patch * c)
        x = self.norm(self.blocks(self.embed(x) + self.pos))
        return x.mean(dim=1), x

    def expand(self, y: torch.Tensor) -> torch.Tensor:
        """(B, T, c) -> (B, N, c): every token repeated for its P points (the padding's dropped)."""
        if self.expand_by == "broadcast":
            b, t, c = y.shape
            return y.unsqueeze(2).expand(b, t, self.patch, c).reshape(b, t * self.patch, c)[:, : self.n_points]
        if self.expand_by == "repeat_interleave":
            return y.repeat_interleave(self.patch, dim=1)[:, : self.n_points]
        raise ValueError(
            f"TransformerBackbone.expand_by must be 'broadcast' or 'repeat_interleave', got {self.expand_by!r}"
        )

    def expand_mse(self, y: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        """``F.mse_loss(self.expand(y), target)`` for y (B, T, c), target (B, N, c), without the expanded tensor.

        ``mse_by = "tokens"`` (the default): every full token's prediction is broadcast against its P points of
        target viewed as (B, T', P, c) (a view), and the last, partial token's against its points: the same squared
        differences, in float32 (y cast before, not after, the expansion), summed and divided by B N c. The
        backward sums each token's P point gradients in float32, where the expansion's backward summed them after
        the cast to y's dtype. ``mse_by = "points"`` (an attribute, for comparison) expands y first, as before.
        """
        if self.mse_by == "points":
            return F.mse_loss(self.expand(y), target)
        if self.mse_by != "tokens":
            raise ValueError(f"TransformerBackbone.mse_by must be 'tokens' or 'points', got {self.mse_by!r}")
        b, n, c = target.shape
        p = self.patch
        full = n // p  # tokens whose P points all exist
        if y.shape != (b, math.ceil(n / p), c):
            raise ValueError(f"expand_mse: y {tuple(y.shape)} is not the tokens of target {tuple(target.shape)}")
        dtype = torch.promote_types(torch.promote_types(y.dtype, target.dtype), torch.float32)
        y = y.to(dtype)  # the dtype mse_loss runs in (autocast: float32), cast on the tokens
        points = target[:, : full * p].view(b, full, p, c)
        total = F.mse_loss(y[:, :full, None].expand(b, full, p, c), points, reduction="sum")
        if full * p < n:
            tail = target[:, full * p :]
            total = total + F.mse_loss(y[:, full, None].expand_as(tail), tail, reduction="sum")
        return total / target.numel()


#: The settings of :attr:`GATLayer.aggregate`, the default first.
AGGREGATES = ("union", "grouped", "gather_table", "gather", "embedding_bag")


class GATLayer(nn.Module):
    """Graph-attention layer (Velickovic et al.) on a fixed k-NN graph, in a pre-norm residual block.

    For node i with neighbours j in N(i) (self included), per head h:
    e_ij = LeakyReLU(a_dst . W x_i + a_src . W x_j), alpha = softmax_j(e), m_i = sum_j alpha_ij W x_j.
    Heads (``heads`` x ``dim`` each) are concatenated and projected back to ``dim``, followed by a 2x GELU MLP.

    Evaluated in an equivalent order that never gathers the projected features (H C per neighbour): the scores
    use a . W x = (W^T a) . x, the neighbours' x are summed first, sum_j alpha_ij x_j, and the head projection W
    is folded into the output projection. A layer gathers (B, N, k, C) instead of (B, N, k, H, C) and runs one
    (H C -> C) product per node instead of two. Under autocast the neighbours' features are gathered in the
    autocast dtype (:func:`gather_rows`; the same values and gradients as gathering in float32 and casting,
    at a third of the memory traffic); ``gather_in_compute_dtype = False`` (an attribute, for comparison)
    gathers in float32.

    How sum_j alpha_ij y_j is formed, ``aggregate`` (an attribute; the same values each way):

    - ``"union"`` (the default): the scores with the heads before the neighbours (B, N, H, k), the softmax over
      the last axis; the sums by :func:`union_neighbour_sum`: each group of ``union_group`` (16) consecutive
      nodes gathers the union of its members' neighbours once (as wide integers) and multiplies it by its dense
      (R H x U) matrix of alpha, in place of one (H x k) @ (k x C) product per node; y's gradient summed over
      the unions' reverse table. :class:`GNNBackbone` runs the layers on the nodes in the reference points'
      Z-order, where consecutive nodes share most neighbours (with dropout > 0 the masks are drawn over the
      heads-first layout: the same distribution, other draws);
    - ``"grouped"``: as ``"union"`` without the unions, in the graph's own order: the block-diagonal (R H x R k)
      matrix of ``group`` (8) nodes' alpha times their R k gathered neighbours (:func:`grouped_neighbour_sum`);
    - ``"gather_table"``: gathered as above (:func:`gather_neighbours`), the gather's backward a sum over the
      graph's reverse table, instead of a float32 copy of the (B, N, k, C) gradient index-added into y with
      atomics;
    - ``"gather"``: gathered as above, the gather's backward an index-add (what the layer ran before);
    - ``"embedding_bag"``: no gathered tensor in the forward pass: :func:`neighbour_sum`'s ``embedding_bag`` sums.

    Without a backward pass to serve (no gradient recorded: inference, evaluation) every setting gathers as
    ``"gather"`` does, so the index tables (made once per batch size, outside any CUDA-graph capture) are made
    for training batches only.
    """

    #: Gather the neighbours' features in the autocast dtype (True) or in the features' own dtype (False).
    gather_in_compute_dtype: bool = True
    #: How sum_j alpha_ij y_j is formed: one of :data:`AGGREGATES`.
    aggregate: str = "union"
    #: Nodes per batched product of the ``"grouped"`` path (:func:`grouped_neighbour_sum`).
    group: int = 8
    #: Nodes per batched product of the ``"union"`` path (:func:`union_neighbour_sum`).
    union_group: int = 16
    #: Columns of the scores' product y (a . W) on the ``"union"`` and ``"grouped"`` paths: the 2 H score columns
    #: padded with zero columns (zero scores, never read) to this many, so that a GPU runs a product of common
    #: tiles rather than one of 2 H = 8 columns (0.2 ms for 68 MB on the H200); the same values.
    score_columns: int = 64

    def __init__(self, dim: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.norm1, self.norm2 = nn.LayerNorm(dim), nn.LayerNorm(dim)
        self.proj = nn.Linear(dim, heads * dim, bias=False)
        self.att_src = nn.Parameter(torch.randn(heads, dim) / math.sqrt(dim))
        self.att_dst = nn.Parameter(torch.randn(heads, dim) / math.sqrt(dim))
        self.out = nn.Linear(heads * dim, dim)
        self.ffn = nn.Sequential(nn.Linear(dim, 2 * dim), nn.GELU(), nn.Dropout(dropout), nn.Linear(2 * dim, dim))
        self.drop = nn.Dropout(dropout)

    def forward(
        self,
        x: torch.Tensor,
        neighbors: torch.Tensor,
        tables: NeighbourTables | None = None,
        unions: UnionTables | None = None,
    ) -> torch.Tensor:
        """x (B, N, C), neighbors (N, k) -> (B, N, C). ``tables``: :func:`neighbour_tables` of ``neighbors`` at
        x's batch size and this layer's heads, ``unions`` (the ``"union"`` path): its :func:`union_tables` (made
        here if None; :class:`GNNBackbone` keeps them per batch size)."""
        b, n, c = x.shape
        heads, k = self.heads, neighbors.shape[1]
        flat = neighbors.reshape(-1)
        y = self.norm1(x)
        w = self.proj.weight.view(heads, c, c)  # W of every head, (H, C_out, C_in)
        att = torch.einsum("hoc,sho->shc", w, torch.stack((self.att_dst, self.att_src))).reshape(2 * heads, c)
        kind = y.device.type
        autocast = kind in ("cuda", "cpu") and torch.is_autocast_enabled(kind)  # (no autocast on "meta")
        dtype = torch.get_autocast_dtype(kind) if autocast else None
        if self.aggregate not in AGGREGATES:
            names = ", ".join(map(repr, AGGREGATES))
            raise ValueError(f"GATLayer.aggregate must be one of {names}, got {self.aggregate!r}")
        # the tables serve the backward pass: without one (inference, evaluation) every path gathers
        training = torch.is_grad_enabled() and (y.requires_grad or att.requires_grad)  # alpha's gradient
        aggregate = self.aggregate if training else "gather"
        if aggregate in ("grouped", "union") and kind == "meta":  # FLOP counts: the model's products, not the zeros
            aggregate = "gather_table"
        if aggregate != "gather":
            tables = neighbour_tables(neighbors, b, heads) if tables is None else tables
        if aggregate == "union" and unions is None:
            unions = union_tables(neighbors, b, heads, self.union_group)
        if aggregate in ("grouped", "union"):
            pooled = self._heads_first(y, att, neighbors, tables, unions if aggregate == "union" else None, dtype)
        else:
            s_dst, s_src = (y @ att.T).split(heads, dim=-1)  # a . W y, (B, N, H) each
            score = F.leaky_relu(s_dst.unsqueeze(2) + s_src.index_select(1, flat).view(b, n, k, heads), 0.2)
            alpha = self.drop(score.softmax(dim=2))  # (B, N, k, H)
            gather_dtype = dtype if self.gather_in_compute_dtype else None
            if aggregate == "gather_table":
                neighbours = gather_neighbours(y, neighbors, tables, gather_dtype)
                pooled = alpha.transpose(2, 3) @ neighbours  # sum_j alpha_ij y_j, (B, N, H, C)
            elif aggregate == "gather":
                neighbours = gather_rows(y, flat, gather_dtype).view(b, n, k, c)
                pooled = alpha.transpose(2, 3) @ neighbours
            else:
                pooled = neighbour_sum(y, alpha, tables, dtype)
        w_out = torch.einsum("phc,hcd->phd", self.out.weight.view(c, heads, c), w).reshape(c, heads * c)
        x = x + F.linear(pooled.reshape(b, n, heads * c), w_out, self.out.bias)
        return x + self.ffn(self.norm2(x))

    def _heads_first(
        self,
        y: torch.Tensor,
        att: torch.Tensor,
        neighbors: torch.Tensor,
        tables: NeighbourTables,
        unions: UnionTables | None,
        dtype,
    ) -> torch.Tensor:
        """The ``"grouped"`` and ``"union"`` paths: scores with the heads before the neighbours, (B, N, H, k), so
        that the softmax runs over the last, contiguous axis; their product padded to ``score_columns``; the
        neighbours' scores gathered with a reverse-table backward (:func:`gather_neighbours`, no atomics); y cast
        once to the compute dtype for the scores and the gather; the sums by :func:`grouped_neighbour_sum`, or
        with ``unions`` by :func:`union_neighbour_sum`. (B, N, H, C)."""
        heads = self.heads
        rows = y if dtype is None else y.to(dtype)  # what autocast's product and the gather would each cast
        padding = max(self.score_columns - 2 * heads, 0)  # zero columns: a product wide enough for common tiles
        scores = rows @ F.pad(att, (0, 0, 0, padding)).T
        s_dst, s_src = scores[..., :heads], scores[..., heads : 2 * heads]  # (B, N, H) each
        s_src = gather_neighbours(s_src, neighbors, tables)  # (B, N, k, H), its backward over the reverse table
        score = F.leaky_relu(s_dst.unsqueeze(3) + s_src.transpose(2, 3), 0.2).contiguous()  # (B, N, H, k)
        alpha = self.drop(score.softmax(dim=3))
        if unions is not None:
            return union_neighbour_sum(rows, alpha, unions, dtype)
        return grouped_neighbour_sum(rows, alpha, neighbors, tables, dtype, self.group)


class GNNBackbone(nn.Module):
    """``depth`` :class:`GATLayer` over the k-NN graph of a reference point cloud, LayerNorm, mean pooling.

    The graph is built once from ``reference_points`` (N, 3), e.g. the material points at the home
    configuration; the points and the (N, k) neighbour indices are buffers, so they are saved with the model.
    t is the per-node output.

    When a training step's layers take the ``"union"`` path, the layers run on the nodes renumbered along the
    reference points' Z-order (:meth:`permuted`; the layers commute with a renumbering of the nodes and the
    graph): z is permuted on the way in and t back on the way out (exact copies), g is pooled from t.
    """

    per_point: ClassVar[bool] = True

    def __init__(self, config: ModelConfig, reference_points: torch.Tensor | None = None) -> None:
        super().__init__()
        if reference_points is None:
            raise ValueError("backbone 'gnn' needs reference_points of shape (n_points, 3) to build its k-NN graph")
        ref = torch.as_tensor(reference_points, dtype=torch.float32)
        if ref.shape != (config.n_points, 3):
            raise ValueError(f"reference_points must have shape ({config.n_points}, 3), got {tuple(ref.shape)}")
        if ref.device.type != "meta" and not torch.isfinite(ref).all():
            raise ValueError("reference_points contains non-finite values")
        self.register_buffer("reference_points", ref)
        self.register_buffer("neighbors", knn_graph(ref, config.knn))
        self.layers = nn.ModuleList(GATLayer(config.width, config.heads, config.dropout) for _ in range(config.depth))
        self.norm = nn.LayerNorm(config.width)
        self.out_dim = self.token_dim = config.width
        self.heads = config.heads
        self._tables: dict[tuple[int, str, int], NeighbourTables] = {}  # (batch, device) -> the layers' index tables
        self._permuted: dict[tuple, PermutedGraph] = {}  # the same for the "union" path's renumbered graph

    @torch.compiler.disable
    def tables(self, batch: int) -> NeighbourTables:
        """:func:`neighbour_tables` of the graph at ``batch``, made once per batch size, device and value of the
        graph (a loaded state dict writes ``neighbors`` in place, which bumps its version counter). Never traced
        by ``torch.compile`` (neither is :meth:`permuted`): the tables are made eagerly, and a compiled step only
        reads them, with no guard on the cache."""
        key = (batch, str(self.neighbors.device), self.neighbors._version)
        if key not in self._tables:
            self._tables[key] = neighbour_tables(self.neighbors, batch, self.heads)
        return self._tables[key]

    @torch.compiler.disable
    def permuted(self, batch: int) -> PermutedGraph:
        """The graph renumbered along the reference points' Z-order (:func:`morton_order`), with its tables at
        ``batch`` (:func:`permuted_graph`, groups of the layers' ``union_group``), made once per batch size,
        device and value of the points and the graph."""
        group = self.layers[0].union_group
        key = (batch, str(self.neighbors.device), self.neighbors._version, self.reference_points._version, group)
        if key not in self._permuted:
            order = morton_order(self.reference_points)
            self._permuted[key] = permuted_graph(self.neighbors, order, batch, self.heads, group)
        return self._permuted[key]

    def forward(self, z: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, N, C) -> g (B, C), t (B, N, C)."""
        x = z
        training = torch.is_grad_enabled() and (z.requires_grad or any(p.requires_grad for p in self.parameters()))
        uses_tables = training and any(layer.aggregate != "gather" for layer in self.layers)
        if uses_tables and z.device.type != "meta" and any(layer.aggregate == "union" for layer in self.layers):
            graph = self.permuted(z.shape[0])  # the layers run on the nodes in Z-order (they commute with it)
            x = permute_nodes(x, graph.order, graph.inverse)
            for layer in self.layers:
                x = layer(x, graph.neighbors, graph.tables, graph.unions)
            x = permute_nodes(self.norm(x), graph.inverse, graph.order)
            return x.mean(dim=1), x
        tables = self.tables(z.shape[0]) if uses_tables else None
        for layer in self.layers:
            x = layer(x, self.neighbors, tables)
        x = self.norm(x)
        return x.mean(dim=1), x

    def expand(self, y: torch.Tensor) -> torch.Tensor:
        """The identity: the tokens are the points."""
        return y

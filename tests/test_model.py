"""Tests of the torch model zoo (CPU only, small sizes; big presets are built on the meta device)."""

import dataclasses
import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from mgwarp.model import (
    BACKBONES,
    FUSIONS,
    PAPER_N_DOF,
    PAPER_N_POINTS,
    PRESETS,
    SCALE_PRESETS,
    CheckpointError,
    ModelConfig,
    Normalizer,
    build_model,
    count_parameters,
    flops_per_sample,
    format_model_table,
    get_preset,
    list_checkpoints,
    list_presets,
    load_model,
    load_trained_model,
    normalization,
    resolve_model_file,
    save_model,
    scale_parameter_count,
)
from mgwarp.model.backbones import CNNBackbone, GATLayer, linear_upsampling
from mgwarp.model.loss import morphoguard_loss
from mgwarp.model.neighbours import gather_rows, knn_graph
from mgwarp.model.profiling import meta_model

N, DOF, B = 64, 5, 3
PAPER_PARAMS_M = {
    "small_5m": 5.9,
    "medium_10m": 10.2,
    "medium_25m": 25.9,
    "large_50m": 51.9,
    "large_100m": 115.4,
    "xlarge_200m": 223.1,
}


def tiny_config(**overrides) -> ModelConfig:
    fields = dict(n_points=N, n_dof=DOF, width=32, depth=2, encoder_hidden=16, knn=8, cross_rank=4)
    return ModelConfig(**(fields | overrides))


def tiny_model(config: ModelConfig, seed: int = 0):
    torch.manual_seed(seed)
    reference = torch.rand(config.n_points, 3) if config.backbone == "gnn" else None
    return build_model(config, reference)


def batch(n_points: int = N, n_dof: int = DOF, size: int = B, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    m0 = torch.rand(size, n_points, 3, generator=g)
    return m0, 0.05 * torch.randn(size, n_points, 3, generator=g), torch.randn(size, n_dof, generator=g)


@pytest.mark.parametrize("name", SCALE_PRESETS)
def test_scale_preset_parameter_counts_match_paper(name):
    config = get_preset(name, PAPER_N_POINTS, PAPER_N_DOF)
    params = count_parameters(meta_model(config))
    assert params == scale_parameter_count(config)
    assert abs(params / 1e6 / PAPER_PARAMS_M[name] - 1) < 0.05
    assert PRESETS[name].paper_params_m == PAPER_PARAMS_M[name]


def test_analytic_count_matches_real_model():
    config = get_preset("small_5m")
    assert count_parameters(build_model(config)) == scale_parameter_count(config)


@pytest.mark.parametrize("name", ["mlp_1_5m", "cnn_resnet18", "gnn_gat4x128"])
def test_backbone_preset_parameter_counts(name):
    params = count_parameters(meta_model(get_preset(name)))
    assert abs(params / 1e6 / PRESETS[name].paper_params_m - 1) < 0.05


def test_transformer_preset_is_encoder_only_6x512():
    config = get_preset("transformer_6x512")
    assert (config.depth, config.width, config.heads) == (6, 512, 4)
    assert 18e6 < count_parameters(meta_model(config)) < 25e6  # documented: ~21M, not the paper's 65M


CASES = [pytest.param("mlp", fusion, {}, id=f"mlp-{fusion}") for fusion in FUSIONS]
CASES += [pytest.param(name, "additive", {}, id=f"{name}-additive") for name in BACKBONES if name != "mlp"]
CASES += [
    pytest.param("transformer", "additive", {"patch_size": 5}, id="transformer-patch5"),
    pytest.param("mlp", "additive", {"hidden_dims": (32, 16)}, id="plain-mlp"),
]


@pytest.mark.parametrize(("backbone", "fusion", "extra"), CASES)
def test_every_fusion_and_backbone_trains(backbone, fusion, extra):
    model = tiny_model(tiny_config(backbone=backbone, fusion=fusion, **extra))
    m0, dm, dq = batch()
    model.train()
    losses = model.loss(m0, dm, dq)
    losses["loss"].backward()
    assert torch.isfinite(losses["loss"]) and losses["loss_g"] > 0
    unused = [name for name, p in model.named_parameters() if p.grad is None]
    assert not unused, f"parameters without gradient: {unused}"
    model.eval()
    out = model(m0, dm)
    assert out.shape == (B, DOF) and torch.isfinite(out).all()


@pytest.mark.slow
def test_tiny_model_overfits_linear_map():
    g = torch.Generator().manual_seed(0)
    n_points, n_dof, samples = 8, 3, 64
    m0 = torch.randn(samples, n_points, 3, generator=g)
    dm = 0.1 * torch.randn(samples, n_points, 3, generator=g)
    a = torch.randn(6 * n_points, n_dof, generator=g) / 7
    dq = torch.cat([m0.flatten(1), 10 * dm.flatten(1)], dim=1) @ a
    config = ModelConfig(n_points=n_points, n_dof=n_dof, width=64, depth=2, encoder_hidden=0, noise_std=0.05)
    torch.manual_seed(0)
    model = build_model(config)
    model.normalizer.fit(m0, dm, dq)

    def eval_loss() -> float:
        model.eval()
        with torch.no_grad():
            return model.loss(m0, dm, dq)["loss_m"].item()

    initial = eval_loss()
    opt = torch.optim.Adam(model.parameters(), lr=3e-3)
    model.train()
    for _ in range(300):
        opt.zero_grad()
        model.loss(m0, dm, dq)["loss"].backward()
        opt.step()
    assert eval_loss() < initial / 10


def test_noise_only_in_training():
    model = tiny_model(tiny_config(dropout=0.1))
    m0, dm, dq = batch()
    model.train()
    train = model.loss(m0, dm, dq)
    assert train["loss_g"] > 0
    assert torch.isclose(train["loss"], train["loss_m"] + train["loss_g"])
    model.eval()
    assert torch.equal(model(m0, dm), model(m0, dm))
    evaluation = model.loss(m0, dm, dq)
    assert evaluation["loss_g"] == 0 and torch.equal(evaluation["loss"], evaluation["loss_m"])


def test_noise_generator_reproducible():
    model = tiny_model(tiny_config()).train()
    m0, dm, dq = batch()
    a = model.loss(m0, dm, dq, generator=torch.Generator().manual_seed(3))["loss"]
    b = model.loss(m0, dm, dq, generator=torch.Generator().manual_seed(3))["loss"]
    c = model.loss(m0, dm, dq, generator=torch.Generator().manual_seed(4))["loss"]
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_zero_noise_std_disables_noise_loss():
    model = tiny_model(tiny_config(noise_std=0.0, lambda_m=2.0)).train()
    losses = model.loss(*batch())
    assert losses["loss_g"] == 0 and torch.isclose(losses["loss"], 2 * losses["loss_m"])
    losses["loss"].backward()
    assert model.noise_head.weight.grad is None
    assert all(p.grad is not None for name, p in model.named_parameters() if not name.startswith("noise_head"))


def test_config_round_trip():
    for name in list_presets():
        config = get_preset(name, 100, 7)
        assert ModelConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    assert ModelConfig(n_points=10, n_dof=2) == get_preset("medium_25m", 10, 2)


@pytest.mark.parametrize(
    ("change", "match"),
    [
        ({"colour": "red"}, "unknown.*colour"),
        ({"width": None}, "width"),
        ({"backbone": "resnet"}, "backbone"),
        ({"fusion": "sum"}, "fusion"),
        ({"depth": 0}, "depth"),
        ({"n_points": True}, "n_points"),
        ({"dropout": 1.0}, "dropout"),
        ({"noise_std": -0.1}, "noise_std"),
        ({"lambda_g": float("nan")}, "lambda_g"),
        ({"kernel_size": 4}, "kernel_size"),
        ({"hidden_dims": [64, 0]}, "hidden_dims"),
        ({"hidden_dims": [64, 32, 16]}, "depth"),
        ({"backbone": "transformer", "width": 30}, "width"),
    ],
)
def test_bad_config_raises(change, match):
    data = tiny_config().to_dict() | change
    with pytest.raises(ValueError, match=match):
        ModelConfig.from_dict(data)


def test_missing_config_key_raises():
    data = tiny_config().to_dict()
    del data["noise_std"]
    with pytest.raises(ValueError, match="missing.*noise_std"):
        ModelConfig.from_dict(data)


def test_unknown_preset_lists_valid_names():
    with pytest.raises(ValueError, match="small_5m"):
        get_preset("huge")


def test_registry_names_every_backbone_and_fusion_class_once():
    """The registry is the one list of names: each names a class of its module, and every backbone / fusion
    class of those modules has a name."""
    import inspect

    from mgwarp.model import backbones, fusion

    for registry, module, suffix in ((BACKBONES, backbones, "Backbone"), (FUSIONS, fusion, "Fusion")):
        classes = [registry[name] for name in registry]
        assert all(c.__module__ == module.__name__ and issubclass(c, torch.nn.Module) for c in classes)
        defined = {c for _, c in inspect.getmembers(module, inspect.isclass) if c.__module__ == module.__name__}
        assert set(classes) == {c for c in defined if c.__name__.endswith(suffix)}
        assert len(set(classes)) == len(registry)
    assert "mlp" in BACKBONES and "nope" not in BACKBONES and "film" in FUSIONS
    with pytest.raises(KeyError):
        BACKBONES["nope"]


def test_model_config_and_presets_load_without_torch():
    """No import circle config <-> backbones/fusion: the settings, presets and registry import no torch."""
    import subprocess
    import sys

    code = (
        "import sys; from mgwarp.model import ModelConfig, get_preset, BACKBONES\n"
        "c = get_preset('small_5m', 1000, 14); ModelConfig.from_dict(c.to_dict()); list(BACKBONES)\n"
        "assert 'torch' not in sys.modules, 'torch imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)


def gat_reference(layer: GATLayer, x: torch.Tensor, neighbors: torch.Tensor) -> torch.Tensor:
    """GAT layer node by node, head by head, in the textbook order: project, score, softmax, sum, concatenate."""
    heads, c = layer.heads, x.shape[-1]
    out = torch.empty_like(x)
    for b in range(x.shape[0]):
        y = torch.nn.functional.layer_norm(x[b], (c,), layer.norm1.weight, layer.norm1.bias, layer.norm1.eps)
        for i in range(x.shape[1]):
            msgs = []
            for h in range(heads):
                w = layer.proj.weight[h * c : (h + 1) * c]
                wy = [w @ y[j] for j in neighbors[i]]
                e = torch.stack([layer.att_dst[h] @ (w @ y[i]) + layer.att_src[h] @ v for v in wy])
                alpha = torch.nn.functional.leaky_relu(e, 0.2).softmax(dim=0)
                msgs.append(sum(a * v for a, v in zip(alpha, wy, strict=True)))
            out[b, i] = x[b, i] + layer.out(torch.cat(msgs))
    return out + layer.ffn(layer.norm2(out))


@pytest.mark.parametrize("aggregate", ["embedding_bag", "gather"])
def test_gat_layer_matches_node_by_node_reference(aggregate):
    torch.manual_seed(3)
    layer = GATLayer(dim=8, heads=3, dropout=0.0).double()
    layer.aggregate = aggregate
    with torch.no_grad():
        for p in layer.parameters():
            p.add_(0.1 * torch.randn_like(p))  # LayerNorm weights and biases away from 1 and 0
    neighbors = knn_graph(torch.rand(10, 3), k=4)
    x = torch.randn(2, 10, 8, dtype=torch.float64)
    torch.testing.assert_close(layer(x, neighbors), gat_reference(layer, x, neighbors), rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize(("length_in", "length_out"), [(33, 1038), (5, 17), (4, 4), (7, 3)])
def test_linear_upsampling_matches_the_half_pixel_formula(length_in, length_out):
    """Row n of the matrix: source x = (n + 0.5) L_in / L_out - 0.5, clamped at 0, split between floor(x) and the
    next sample (the last sample alone at the end), as F.interpolate(mode="linear", align_corners=False)."""
    want = np.zeros((length_out, length_in))
    for n in range(length_out):
        x = max((n + 0.5) * length_in / length_out - 0.5, 0.0)
        i = int(x)
        j = min(i + 1, length_in - 1)
        want[n, i] += 1.0 - (x - i)
        want[n, j] += x - i
    got = linear_upsampling(length_in, length_out).numpy()
    assert got.shape == (length_out, length_in)
    np.testing.assert_allclose(got, want, atol=1e-6)
    np.testing.assert_allclose(got.sum(axis=1), 1.0, atol=1e-6)


def test_cnn_token_features_by_matmul_equal_f_interpolate_with_their_gradients():
    """The CNN's expanded t from the interpolation matrix equals F.interpolate's, values and gradients (float64)."""
    config = tiny_config(backbone="cnn")
    torch.manual_seed(0)
    backbone = CNNBackbone(config).double().eval()
    z = torch.randn(3, config.n_points, config.width, dtype=torch.float64)
    outputs = {}
    for mode in ("matmul", "interpolate"):
        backbone.upsample = mode
        x = z.clone().requires_grad_(True)
        g, t = backbone(x)
        t = backbone.expand(t)
        weights = torch.linspace(-1, 1, t.numel(), dtype=torch.float64).view_as(t)
        ((t * weights).sum() + g.sum()).backward()
        outputs[mode] = (g.detach(), t.detach(), x.grad)
    for name, a, b in zip(("g", "t", "dL/dz"), outputs["matmul"], outputs["interpolate"], strict=True):
        assert a.shape == b.shape, name
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12, msg=name)
    assert outputs["matmul"][1].shape == (3, config.n_points, backbone.token_dim)
    backbone.upsample = "nearest"
    with pytest.raises(ValueError, match="upsample must be"):
        backbone.expand(backbone(z)[1])


@pytest.mark.parametrize(
    ("backbone", "upsample"), [("cnn", "matmul"), ("cnn", "interpolate"), ("transformer", None), ("gnn", None)]
)
def test_noise_head_on_tokens_equals_the_head_on_the_expanded_tokens(backbone, upsample):
    """The loss runs the noise head on the backbone's T tokens and expands its output to the N points: the same
    loss and parameter gradients (float64) as the head on every point of the expanded token features."""
    config = tiny_config(backbone=backbone, patch_size=3, noise_std=0.5, dropout=0.0)
    assert N % 3 != 0  # the Transformer's last token is padded
    model = tiny_model(config).double().train()
    if upsample is not None:
        model.backbone.upsample = upsample
    m0, dm, dq = (x.double() for x in batch())

    def expanded_first() -> dict[str, torch.Tensor]:  # the head on every point of the expanded t
        norm, cfg = model.normalizer, model.config
        z = model.features(norm.normalize_m0(m0), norm.normalize_dm(dm))
        noise = cfg.noise_std * torch.randn(z.shape, generator=torch.Generator().manual_seed(7), dtype=z.dtype)
        g, t = model.backbone(z + noise)
        noise_pred = model.noise_head(model.backbone.expand(t))
        loss_g = F.mse_loss(noise_pred, noise)
        return morphoguard_loss(model.head(g), norm.normalize_dq(dq), loss_g, cfg.lambda_m, cfg.lambda_g)

    results = []
    for loss_fn in (lambda: model.loss(m0, dm, dq, generator=torch.Generator().manual_seed(7)), expanded_first):
        model.zero_grad()
        losses = loss_fn()
        losses["loss"].backward()
        results.append((losses, {k: p.grad.clone() for k, p in model.named_parameters() if p.grad is not None}))
    (tokens, grads_tokens), (points, grads_points) = results
    assert float(tokens["loss_g"].detach()) > 0
    for key in ("loss", "loss_m", "loss_g"):
        torch.testing.assert_close(tokens[key], points[key], rtol=1e-12, atol=1e-14)
    assert grads_tokens.keys() == grads_points.keys() and "noise_head.weight" in grads_tokens
    for name, grad in grads_tokens.items():
        torch.testing.assert_close(grad, grads_points[name], rtol=1e-9, atol=1e-12, msg=name)


def test_knn_graph_matches_brute_force():
    points = torch.rand(30, 3)
    neighbors = knn_graph(points, k=5)
    for i, row in enumerate(neighbors):
        dist = ((points - points[i]) ** 2).sum(dim=1)
        assert row[0] == i
        assert set(row.tolist()) == set(torch.argsort(dist)[:5].tolist())


def test_gnn_needs_reference_points():
    with pytest.raises(ValueError, match="reference_points"):
        build_model(tiny_config(backbone="gnn"))
    with pytest.raises(ValueError, match="reference_points"):
        build_model(tiny_config(backbone="gnn"), torch.rand(N + 1, 3))


def test_bad_inputs_raise():
    model = tiny_model(tiny_config())
    m0, dm, dq = batch()
    nan = m0.clone()
    nan[0, 3, 1] = float("nan")
    bad_calls = [
        (lambda: model(m0[..., :2], dm[..., :2]), "m0"),
        (lambda: model(m0[:, :-1], dm[:, :-1]), "n_points=64"),
        (lambda: model(m0, dm[:2]), "dm"),
        (lambda: model(m0[0], dm[0]), "m0"),
        (lambda: model(nan, dm), "non-finite"),
        (lambda: model(m0, dm / 0), "dm contains non-finite"),
        (lambda: model.loss(m0, dm, dq[:, :2]), "dq"),
        (lambda: model.loss(m0, dm, dq * float("inf")), "dq contains non-finite"),
    ]
    for call, match in bad_calls:
        with pytest.raises(ValueError, match=match):
            call()


def test_normalizer_round_trip():
    g = torch.Generator().manual_seed(0)
    m0 = torch.rand(50, 20, 3, generator=g) * torch.tensor([1.0, 2.0, 0.5]) + 3
    dm = 0.01 * torch.randn(50, 20, 3, generator=g)
    dq = torch.randn(50, 4, generator=g) * torch.tensor([0.1, 1.0, 2.0, 0.0])
    norm = Normalizer(4).fit(m0.numpy(), dm, dq)
    m0_n = norm.normalize_m0(m0).reshape(-1, 3)
    torch.testing.assert_close(m0_n.mean(0), torch.zeros(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(m0_n.std(0, unbiased=False), torch.ones(3), atol=1e-5, rtol=0)
    torch.testing.assert_close(norm.denormalize_dq(norm.normalize_dq(dq)), dq)
    torch.testing.assert_close(norm.normalize_dm(dm) * norm.dm_std + norm.dm_mean, dm)
    assert norm.dq_std[3] == 1  # constant joint: centred only
    copy = Normalizer(4)
    copy.load_state_dict(norm.state_dict())
    stats = {k: v.numpy() for k, v in norm.state_dict().items()}
    for other in (copy, Normalizer.from_stats(**stats)):
        for key, value in norm.state_dict().items():
            torch.testing.assert_close(other.state_dict()[key], value)
    with pytest.raises(ValueError, match="dq_mean"):
        Normalizer(4).set_stats(**(stats | {"dq_mean": np.zeros(3)}))


def test_a_rarely_moving_joint_gets_the_dq_std_floor():
    """A joint that moves in 2 of 1,000 samples (std 3e-5) is scaled by MIN_DQ_STD, not by its own std, so its rare
    moves do not swamp the loss; a constant joint stays centred only, the others keep their std."""
    rng = np.random.default_rng(1)
    dq = np.zeros((1000, 3))
    dq[:, 0] = rng.normal(0, 0.1, 1000)
    dq[:2, 1] = 1e-3
    norm = Normalizer(3).fit(rng.normal(size=(1000, 4, 3)), rng.normal(size=(1000, 4, 3)), dq)
    assert dq[:, 1].std() < normalization.MIN_DQ_STD
    np.testing.assert_allclose(norm.dq_std.numpy(), [dq[:, 0].std(), normalization.MIN_DQ_STD, 1.0], rtol=1e-5)


def test_normalizer_fit_in_chunks_matches_numpy(monkeypatch):
    monkeypatch.setattr(normalization, "FIT_CHUNK", 7)
    rng = np.random.default_rng(0)
    m0, dm, dq = rng.normal(1.0, 0.3, (30, 5, 3)), rng.normal(0, 0.01, (30, 5, 3)), rng.normal(0, 1, (30, 2))
    norm = Normalizer(2).fit(m0, dm, dq)
    for name, x in (("m0", m0), ("dm", dm), ("dq", dq)):
        flat = x.reshape(-1, x.shape[-1])
        np.testing.assert_allclose(getattr(norm, f"{name}_mean").numpy(), flat.mean(0), rtol=1e-6, atol=1e-9)
        np.testing.assert_allclose(getattr(norm, f"{name}_std").numpy(), flat.std(0), rtol=1e-5)


def test_forward_returns_raw_units():
    model = tiny_model(tiny_config()).eval()
    m0, dm, dq = batch(size=16)
    model.normalizer.fit(m0, dm, 10 * dq + 2)
    norm = model.normalizer
    expected = norm.denormalize_dq(model.predict_normalized(norm.normalize_m0(m0), norm.normalize_dm(dm)))
    torch.testing.assert_close(model(m0.double(), dm.double()), expected)


def test_checkpoint_round_trip(tmp_path):
    model = tiny_model(tiny_config(backbone="gnn"))
    m0, dm, dq = batch()
    model.normalizer.fit(m0, dm, dq)
    path = tmp_path / "model.safetensors"
    save_model(model.eval(), path)
    loaded = load_model(path)
    assert loaded.config == model.config
    torch.testing.assert_close(loaded(m0, dm), model(m0, dm), rtol=0, atol=0)


def test_a_trained_model_loads_from_its_run_without_training_code(tmp_path):
    """``load_trained_model`` finds a run directory's newest checkpoint (or takes a checkpoint folder or model
    file), in a process that never imports ``mgwarp.train``; corrupt and missing files are named."""
    import subprocess
    import sys

    model = tiny_model(tiny_config())
    m0, dm, _ = batch()
    for epoch in (1, 3):
        folder = tmp_path / "run" / "checkpoints" / f"epoch_{epoch:04d}"
        folder.mkdir(parents=True)
        save_model(model.eval(), folder / "model.safetensors")
    (tmp_path / "run" / "checkpoints" / "epoch_0009.tmp").mkdir()  # an unfinished one: not a checkpoint
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["epoch_0001", "epoch_0003"]
    newest = tmp_path / "run" / "checkpoints" / "epoch_0003" / "model.safetensors"
    for where in ("run", "run/checkpoints/epoch_0003", "run/checkpoints/epoch_0003/model.safetensors"):
        assert resolve_model_file(tmp_path / where) == newest
    torch.testing.assert_close(load_trained_model(tmp_path / "run")(m0, dm), model(m0, dm), rtol=0, atol=0)
    code = (
        "import sys; from mgwarp.model import load_trained_model\n"
        f"load_trained_model({str(tmp_path / 'run')!r})\n"
        "assert 'mgwarp.train' not in sys.modules, 'mgwarp.train imported'"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    newest.write_bytes(b"not a model")
    with pytest.raises(CheckpointError, match=r"epoch_0003/model\.safetensors: not a readable MorphoGuard model"):
        load_trained_model(tmp_path / "run")
    with pytest.raises(FileNotFoundError, match="no model at"):
        load_trained_model(tmp_path / "nothing")


def test_flops_match_analytic_mac_count():
    config = tiny_config(encoder_hidden=16)
    w, h = config.width, config.encoder_hidden
    macs = 2 * (3 * N * h + h * w) + config.depth * 2 * w * w + w * DOF
    assert flops_per_sample(config) == 2 * macs


def test_model_table_lists_every_preset():
    table = format_model_table(PAPER_N_POINTS, PAPER_N_DOF)
    assert table.startswith("| preset |")
    for name, preset in PRESETS.items():
        assert f"| {name} |" in table and f"| {preset.paper_params_m:.1f} |" in table
    assert "| 30.59 |" in table


def test_meta_model_is_not_materialised():
    assert all(p.is_meta for p in meta_model(get_preset("xlarge_200m")).parameters())
    assert dataclasses.replace(get_preset("small_5m"), n_points=3).n_points == 3


def test_gather_rows_in_another_dtype_equals_gather_then_cast_with_gradients():
    torch.manual_seed(0)
    x = torch.randn(2, 7, 5, dtype=torch.float64, requires_grad=True)
    index = torch.tensor([3, 0, 3, 6, 1, 3, 2])  # repeats: the backward must add them
    weights = torch.randn(2, 7, 5)
    got = gather_rows(x, index, torch.float32)
    assert got.dtype == torch.float32 and got.shape == (2, 7, 5)
    (got * weights).sum().backward()
    grad, x.grad = x.grad, None
    want = x.index_select(1, index).to(torch.float32)
    (want * weights).sum().backward()
    assert torch.equal(got, want) and torch.equal(grad, x.grad) and grad.dtype == torch.float64
    assert gather_rows(x, index) is not None and gather_rows(x, index).dtype == torch.float64


def test_gat_layer_under_autocast_gathers_in_bf16_with_the_float32_results():
    """Under bf16 autocast (CPU) the layer gathers its neighbours in bf16: the output and every gradient equal
    those of gathering in float32 and letting the product cast (gather_in_compute_dtype = False)."""
    torch.manual_seed(1)
    layer = GATLayer(dim=16, heads=2, dropout=0.0)
    layer.aggregate = "gather"  # the setting applies to the gathering path
    neighbors = knn_graph(torch.rand(12, 3), k=4)
    z = torch.randn(3, 12, 16)
    results = {}
    for in_compute_dtype in (True, False):
        layer.gather_in_compute_dtype = in_compute_dtype
        layer.zero_grad()
        x = z.clone().requires_grad_(True)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            y = layer(x, neighbors)
        (y.float() * torch.linspace(-1, 1, y.numel()).view_as(y)).sum().backward()
        results[in_compute_dtype] = [y.detach(), x.grad] + [p.grad for p in layer.parameters()]
    assert GATLayer.gather_in_compute_dtype  # the default; the loop set the instance's attribute only
    for a, b in zip(results[True], results[False], strict=True):
        assert torch.equal(a, b)


def test_cnn_channels_last_layout_equals_conv1d_with_gradients_and_running_statistics():
    """CNNBackbone.layout = "channels_last" (2-D convolutions of height 1 on channels-last tensors) gives the
    Conv1d network's features, gradients and BatchNorm running statistics (float64, training mode), and its
    eval-mode features."""
    config = tiny_config(backbone="cnn", dropout=0.0)
    z = torch.randn(3, config.n_points, config.width, dtype=torch.float64)
    results = {}
    for layout in ("ncl", "channels_last"):
        torch.manual_seed(0)
        backbone = CNNBackbone(config).double().train()
        backbone.layout = layout
        x = z.clone().requires_grad_(True)
        g, t = backbone(x)
        assert t.shape[0] == 3 and t.shape[2] == backbone.token_dim and 1 <= t.shape[1] < config.n_points
        weights = torch.linspace(-1, 1, t.numel(), dtype=torch.float64).view_as(t)
        ((t * weights).sum() + g.square().sum()).backward()
        buffers = [b.clone() for b in backbone.buffers()]
        backbone.eval()
        evaluated = backbone(z)
        results[layout] = [g.detach(), t.detach(), x.grad, *(p.grad for p in backbone.parameters()), *buffers]
        results[layout] += list(evaluated)
    assert len(results["ncl"]) == len(results["channels_last"])
    for a, b in zip(results["ncl"], results["channels_last"], strict=True):  # float64 rounding of other sum orders
        torch.testing.assert_close(a, b, rtol=1e-8, atol=1e-10)
    backbone.layout = "nchw"
    with pytest.raises(ValueError, match="layout must be"):
        backbone(z)

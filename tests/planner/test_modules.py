"""The SRI, TRI and HTD modules alone: shapes, dtypes, the paper's layer widths, and the GenAD choices."""
import numpy as np
import pytest
import torch

from planner.errors import PlannerError
from planner.htd import DistributionEncoder, HierarchicalTrajectoryDecoder, MLPTrajectoryDecoder, TrajectoryStream
from planner.sri import GTTrajectoryEncoder, StrategicReasoningInjector, StrategyAdapter
from planner.tri import TacticalReasoningIntegrator
from schemas.commands import ALL_COMBINATIONS, OPTIONS, onehot

DTYPES = [torch.float32, torch.float64, torch.bfloat16]


def _gen(seed=0):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------------------------------------------- SRI
@pytest.mark.parametrize("dtype", DTYPES)
def test_strategy_adapter_maps_the_stored_embedding_to_the_query_width(dtype):
    adapter = StrategyAdapter(text_dim=384, query_dim=64).to(dtype)
    out = adapter(torch.randn(5, 384))  # the store's float32, cast to the module's dtype
    assert out.shape == (5, 64) and out.dtype == dtype
    with pytest.raises(PlannerError, match=r"\(\.\.\., 384\), got \(5, 512\)"):
        adapter(torch.randn(5, 512))


def test_sri_residual_injection_broadcasts_over_vads_query_shape_and_skips_absent_frames():
    torch.manual_seed(0)
    sri = StrategicReasoningInjector(text_dim=24, query_dim=32)
    q, s = torch.randn(4, 1, 32), torch.randn(4, 24)
    q2, f = sri(q, s)
    assert q2.shape == (4, 1, 32) and f.shape == (4, 32)
    torch.testing.assert_close(q2, q + sri.adapter(s)[:, None, :])
    present = torch.tensor([True, False, True, False])
    q3, f3 = sri(q, s, present)
    torch.testing.assert_close(q3[~present], q[~present])
    assert (f3[~present] == 0).all() and torch.equal(f3[present], f[present])
    with pytest.raises(PlannerError, match="B = 4"):
        sri(q, s[:3])


@pytest.mark.parametrize("dtype", DTYPES)
def test_gt_encoder_shapes_for_algorithm_1s_layout(dtype):
    enc = GTTrajectoryEncoder(out_dim=64, num_layers=3).to(dtype)
    assert enc(torch.randn(5, 6, 2)).shape == (5, 64)
    out = enc(torch.randn(5, 3, 6, 2, dtype=dtype))  # (B, N, T, D)
    assert out.shape == (5, 3, 64) and out.dtype == dtype
    assert len(enc.layers) == 3 and [m.mlp[0].in_features for m in enc.layers] == [2, 64, 64]


def test_gt_encoder_subgraph_layer_concatenates_its_max_and_pools_at_the_end():
    torch.manual_seed(1)
    enc = GTTrajectoryEncoder(out_dim=16, num_layers=2)
    x = torch.randn(3, 6, 2)
    h = enc.layers[0](x)
    # the second half of each point's feature is the max over the T points of the first half, expanded
    torch.testing.assert_close(h[..., 8:], h[..., :8].amax(dim=1, keepdim=True).expand(3, 6, 8))
    torch.testing.assert_close(enc(x), enc.layers[1](h).amax(dim=1))
    # max-pooling everywhere: Algorithm 1 does not see the order of the points
    torch.testing.assert_close(enc(x[:, torch.randperm(6)]), enc(x))
    with pytest.raises(PlannerError, match="even"):
        GTTrajectoryEncoder(out_dim=15)


# ---------------------------------------------------------------------------------------------------- TRI
@pytest.mark.parametrize("dtype", DTYPES)
def test_tri_concatenates_per_category_embeddings_by_control_level(dtype):
    torch.manual_seed(2)
    tri = TacticalReasoningIntegrator(command_dim=16).to(dtype)
    choices = ALL_COMBINATIONS[:7]
    onehots = torch.from_numpy(np.stack([onehot(c) for c in choices]))  # int8, as stored
    g_reactive, g_regulatory = tri(onehots)
    assert g_reactive.shape == g_regulatory.shape == (7, 16) and g_reactive.dtype == dtype
    for row, c in enumerate(choices):
        e = {cat: tri.embeddings[cat][OPTIONS[cat].index(c[cat])] for cat in OPTIONS}
        torch.testing.assert_close(g_reactive[row], torch.cat([e["direction"], e["emergency"]]))
        torch.testing.assert_close(g_regulatory[row], torch.cat([e["lane"], e["speed"]]))
    assert {cat: tuple(p.shape) for cat, p in tri.embeddings.items()} == {cat: (3, 8) for cat in OPTIONS}


def test_tri_sum_fusion_and_the_zero_one_hot_of_a_missing_command():
    torch.manual_seed(3)
    tri = TacticalReasoningIntegrator(command_dim=16, fusion="sum")
    vec = torch.from_numpy(onehot(ALL_COMBINATIONS[40]))
    g_reactive, _ = tri(vec[None])
    e = tri.embed(vec[None])
    torch.testing.assert_close(g_reactive, e["direction"] + e["emergency"])
    assert g_reactive.shape == (1, 16)
    zero_r, zero_g = tri(torch.zeros(2, 12))
    assert not zero_r.any() and not zero_g.any()
    with pytest.raises(PlannerError, match="ONEHOT_SLOTS"):
        tri(torch.zeros(2, 13))
    with pytest.raises(PlannerError, match="fusion"):
        TacticalReasoningIntegrator(fusion="mean")


# ---------------------------------------------------------------------------------------------------- HTD
def test_distribution_encoder_has_algorithm_2s_widths():
    d, latent = 40, 8
    enc = DistributionEncoder(d, latent)
    convs = [m for m in enc.modules() if isinstance(m, torch.nn.Conv1d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size) for c in convs] == [
        (d, 2 * d, (1,)), (2 * d, 2 * d, (1,)), (2 * d, d // 2, (1,)), (d // 2, 2 * latent, (1,))]
    assert any(isinstance(m, torch.nn.AdaptiveAvgPool1d) for m in enc.modules())
    expected = ((d * 2 * d + 2 * d) + (2 * d * 2 * d + 2 * d) + (2 * d * (d // 2) + d // 2)
                + (d // 2 * 2 * latent + 2 * latent))
    assert sum(p.numel() for p in enc.parameters()) == expected


@pytest.mark.parametrize("dtype", DTYPES)
def test_distribution_encoder_shapes_pooling_and_clamp(dtype):
    torch.manual_seed(4)
    enc = DistributionEncoder(24, latent_dim=6, min_log_sigma=-2.0, max_log_sigma=1.5).to(dtype)
    x = torch.randn(3, 5, 24, dtype=dtype)
    mu, log_sigma = enc(x)
    assert mu.shape == log_sigma.shape == (3, 6) and mu.dtype == dtype
    assert enc(x[:, 0])[0].shape == (3, 6)  # (B, D): one position
    # average pooling over the positions: their order does not matter
    torch.testing.assert_close(enc(x[:, [4, 2, 0, 1, 3]])[0], mu, atol=2e-2 if dtype == torch.bfloat16 else 1e-5,
                               rtol=2e-2 if dtype == torch.bfloat16 else 1e-5)
    with torch.no_grad():
        enc.last[1].bias[6:] = 100.0
    assert (enc(x)[1] == 1.5).all()
    with torch.no_grad():
        enc.last[1].bias[6:] = -100.0
    assert (enc(x)[1] == -2.0).all()


def test_trajectory_stream_splits_f_ego_into_the_initial_gru_state():
    torch.manual_seed(5)
    stream = TrajectoryStream(latent_dim=8, ego_dim=32, horizon=6, num_layers=4)
    assert stream.hidden_dim == 8 and stream.init_proj is None
    z, f = torch.randn(3, 8), torch.randn(3, 32)
    out = stream(z, f)
    assert out.shape == (3, 1, 6, 2)
    h0 = f.reshape(3, 4, 8).transpose(0, 1).contiguous()  # sample b's layer-k state: f[b, 8k:8k+8]
    h, _ = stream.gru(z[:, None].expand(3, 6, 8), h0)
    torch.testing.assert_close(out[:, 0], stream.mlp(h))
    # per sample: sample 0's trajectory does not depend on sample 1's features
    f2 = f.clone()
    f2[1] += 1
    torch.testing.assert_close(stream(z, f2)[0], out[0])
    with pytest.raises(PlannerError, match="gru_init='linear'"):
        TrajectoryStream(latent_dim=8, ego_dim=30, horizon=6, num_layers=4, hidden_dim=8)
    linear = TrajectoryStream(latent_dim=8, ego_dim=30, horizon=6, num_layers=4, hidden_dim=16, init="linear",
                              num_modes=3)
    assert linear(z, torch.randn(3, 30)).shape == (3, 3, 6, 2)


def _htd_inputs(b=4, ego=32, cmd=16, seed=6):
    g = _gen(seed)
    return (torch.randn(b, ego, generator=g), torch.randn(b, cmd, generator=g), torch.randn(b, cmd, generator=g),
            torch.randn(b, 6, 2, generator=g))


@pytest.mark.parametrize("dtype", DTYPES)
def test_htd_shapes_and_dtypes(dtype):
    torch.manual_seed(7)
    htd = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8).to(dtype)
    f, gr, gg, gt = (t.to(dtype) for t in _htd_inputs())
    out = htd(f, gr, gg, gt=gt)
    assert out.fine.shape == out.coarse.shape == (4, 1, 6, 2) and out.fine.dtype == dtype
    for level in ("coarse", "fine"):
        for dist in (out.current[level], out.future[level]):
            assert dist[0].shape == dist[1].shape == (4, 8) and dist[0].dtype == dtype
    assert htd.coarse_current.in_dim == 32 + 16 and htd.coarse_future.in_dim == 32 + 16 + 12
    assert htd.fine_current.in_dim == 32 + 8 + 16 and htd.fine_future.in_dim == 32 + 8 + 16 + 12
    assert htd.eval()(f, gr, gg).future is None


def test_htd_draws_from_the_future_distribution_in_training_and_the_current_mean_otherwise():
    torch.manual_seed(8)
    # sigma = e^-30: a draw is its mean, so which distribution was drawn from shows
    htd = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8, min_log_sigma=-30.0,
                                        max_log_sigma=-30.0)
    f, gr, gg, gt = _htd_inputs()
    train = htd.train()(f, gr, gg, gt=gt)
    torch.testing.assert_close(train.z["coarse"], train.future["coarse"][0])
    torch.testing.assert_close(train.z["fine"], train.future["fine"][0])
    assert not torch.allclose(train.z["coarse"], train.current["coarse"][0])
    for out in (htd.eval()(f, gr, gg, gt=gt), htd.eval()(f, gr, gg), htd.train()(f, gr, gg)):
        assert torch.equal(out.z["coarse"], out.current["coarse"][0])
        assert torch.equal(out.z["fine"], out.current["fine"][0])
    # the fine layer reads the coarse code that was drawn
    fine_in = torch.cat([f, train.z["coarse"], gg], dim=-1)
    torch.testing.assert_close(train.current["fine"][0], htd.fine_current(fine_in)[0])


def test_htd_inference_mean_is_deterministic_and_sample_is_not():
    torch.manual_seed(9)
    f, gr, gg, _ = _htd_inputs()
    mean = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8).eval()
    assert torch.equal(mean(f, gr, gg).fine, mean(f, gr, gg).fine)
    sample = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8, inference="sample").eval()
    assert not torch.equal(sample(f, gr, gg).fine, sample(f, gr, gg).fine)


def test_htd_coarse_posterior_reads_the_bezier_or_the_fine_ground_truth():
    from planner.losses import coarse_trajectory_gt

    torch.manual_seed(10)
    f, gr, gg, gt = _htd_inputs()
    for mode, seen in (("coarse_gt", coarse_trajectory_gt(gt)), ("gt", gt)):
        htd = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8, coarse_posterior=mode)
        out = htd(f, gr, gg, gt=gt)
        want = htd.coarse_future(torch.cat([f, gr, seen.flatten(1)], dim=-1))
        torch.testing.assert_close(out.future["coarse"][0], want[0])


def test_htd_without_commands_and_its_input_checks():
    htd = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=0, latent_dim=8, share_streams=True)
    assert htd.coarse_stream is htd.fine_stream and htd.coarse_current.in_dim == 32
    f, _, _, gt = _htd_inputs()
    assert htd(f, gt=gt).fine.shape == (4, 1, 6, 2)
    with pytest.raises(PlannerError, match=r"g_reactive of shape \(4, 16\), got None"):
        HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8)(f)
    with pytest.raises(PlannerError, match=r"\(4, 6, 2\), got \(4, 5, 2\)"):
        htd(f, gt=gt[:, :5])
    with pytest.raises(PlannerError, match="inference"):
        HierarchicalTrajectoryDecoder(inference="mode")


def test_htd_streams_read_their_layers_command_with_latent_plus_commands():
    torch.manual_seed(11)
    f, gr, gg, gt = _htd_inputs()
    htd = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8, stream_inputs="latent+commands").eval()
    assert htd.coarse_stream.gru.input_size == htd.fine_stream.gru.input_size == 8 + 16
    out = htd(f, gr, gg)
    # each stream is GRU(repeat([z; g], T), f_ego) with its own layer's command feature
    h0 = f.reshape(4, 4, 8).transpose(0, 1).contiguous()
    for stream, z, g, got in ((htd.fine_stream, out.z["fine"], gg, out.fine),
                              (htd.coarse_stream, out.z["coarse"], gr, out.coarse)):
        h, _ = stream.gru(torch.cat([z, g], dim=-1)[:, None].expand(4, 6, 24), h0)
        torch.testing.assert_close(got[:, 0], stream.mlp(h))
    # the fine stream reads g_regulatory directly: with its latent held, the trajectory still follows it
    z_f = out.z["fine"]
    moved = htd.fine_stream(z_f, f, gg + 1.0)
    assert not torch.allclose(moved, htd.fine_stream(z_f, f, gg))
    with pytest.raises(PlannerError, match=r"context of shape \(4, 16\), got None"):
        htd.fine_stream(z_f, f)
    # the default is the paper's: the latent alone
    assert HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, latent_dim=8).fine_stream.gru.input_size == 8
    # without commands there is nothing to add; one shared stream cannot read two command features
    alone = HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=0, latent_dim=8, stream_inputs="latent+commands")
    assert alone.fine_stream.gru.input_size == 8 and alone(f).fine.shape == (4, 1, 6, 2)
    with pytest.raises(PlannerError, match="share_streams"):
        HierarchicalTrajectoryDecoder(ego_dim=32, command_dim=16, share_streams=True, stream_inputs="latent+commands")
    with pytest.raises(PlannerError, match="stream_inputs must be one of"):
        HierarchicalTrajectoryDecoder(stream_inputs="commands")


@pytest.mark.parametrize("dtype", DTYPES)
def test_mlp_decoder_is_vads_ego_fut_decoder_shape(dtype):
    dec = MLPTrajectoryDecoder(in_dim=48, horizon=6, num_modes=3).to(dtype)
    linears = [m for m in dec.modules() if isinstance(m, torch.nn.Linear)]
    assert [(m.in_features, m.out_features) for m in linears] == [(48, 48), (48, 48), (48, 36)]
    out = dec(torch.randn(2, 48, dtype=dtype))
    assert out.shape == (2, 3, 6, 2) and out.dtype == dtype

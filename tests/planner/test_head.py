"""ReALADHead: shapes and dtypes, the losses wired as the paper writes them, the Table 3 ablations, gradients
to every parameter, determinism under a seed, and a tiny fixed batch learned."""
import itertools

import numpy as np
import pytest
import torch

import planner
from planner import PlannerError, ReALADConfig, ReALADHead
from planner.losses import coarse_trajectory_gt, displacement_loss, hier_kl, similarity_loss, trajectory_l1
from schemas.commands import ALL_COMBINATIONS, onehot
from schemas.errors import RealadError

SMALL = dict(query_dim=32, text_dim=24, latent_dim=8, command_dim=16)
TABLE_3 = list(itertools.product([False, True], repeat=3))  # (use_sri, use_tri, use_htd), rows 0..7


def batch(b=6, query_dim=32, text_dim=24, seed=0):
    g = torch.Generator().manual_seed(seed)
    commands = [ALL_COMBINATIONS[i] for i in torch.randint(len(ALL_COMBINATIONS), (b,), generator=g)]
    return dict(
        ego=torch.randn(b, 1, query_dim, generator=g),
        strategy_emb=torch.randn(b, text_dim, generator=g),
        command_onehot=torch.from_numpy(np.stack([onehot(c) for c in commands])),
        gt_traj=torch.randn(b, 6, 2, generator=g).cumsum(1) * 0.3 + torch.tensor([0.0, 1.0]),
    )


def test_public_names():
    assert planner.ReALADHead is ReALADHead
    assert callable(planner.losses.coarse_trajectory_gt) and callable(planner.losses.hier_kl)
    assert issubclass(PlannerError, RealadError) and issubclass(PlannerError, ValueError)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_forward_shapes_and_dtypes(dtype):
    torch.manual_seed(0)
    head = ReALADHead(**SMALL).to(dtype)
    x = batch()
    x["ego"] = x["ego"].to(dtype)
    out = head(**x)
    assert out.fine.shape == out.coarse.shape == (6, 6, 2) and out.fine.dtype == dtype
    assert out.ego_query.shape == (6, 1, 32) and out.f_strategy.shape == (6, 32)
    assert set(out.losses) == {"loss_plan", "loss_sim", "loss_gt_recon", "loss_coarse", "loss_hier_kl"}
    assert all(v.shape == () and v.dtype == dtype and torch.isfinite(v) for v in out.losses.values())
    torch.testing.assert_close(out.loss, sum(out.losses.values()))
    head.eval()
    no_gt = head(x["ego"], x["strategy_emb"], x["command_onehot"])
    assert no_gt.losses == {} and no_gt.fine.shape == (6, 6, 2)
    with pytest.raises(PlannerError, match="gt_traj"):
        no_gt.loss


def test_the_losses_are_the_papers_terms_with_its_weights():
    torch.manual_seed(1)
    head = ReALADHead(**SMALL).eval()  # eval: the latents are the current means, so a rerun is exact
    x = batch()
    out = head(**x)
    gt = x["gt_traj"]
    cfg = head.config
    assert (cfg.lambda_sim, cfg.lambda_gt_recon, cfg.lambda_coarse, cfg.lambda_kl) == (1.0, 0.5, 0.5, 1.0)
    assert (cfg.beta_c, cfg.beta_f) == (0.5, 1.0)
    f_gt = head.sri.encode_gt(gt)
    torch.testing.assert_close(out.losses["loss_sim"], similarity_loss(out.f_strategy, f_gt))
    torch.testing.assert_close(out.losses["loss_plan"], trajectory_l1(out.fine, gt))
    torch.testing.assert_close(out.losses["loss_coarse"], 0.5 * trajectory_l1(out.coarse, coarse_trajectory_gt(gt)))
    g_reactive, g_regulatory = head.tri(x["command_onehot"])
    recon = head.decoder(f_gt, g_reactive, g_regulatory).fine[:, 0]  # Dec(F_gt): the HTD on F_gt in place of f_ego
    torch.testing.assert_close(out.losses["loss_gt_recon"], 0.5 * displacement_loss(recon, gt))
    cur, fut = out.htd.current, out.htd.future
    kl = hier_kl((cur["coarse"][0], cur["fine"][0]), (cur["coarse"][1], cur["fine"][1]),
                 (fut["coarse"][0], fut["fine"][0]), (fut["coarse"][1], fut["fine"][1]), beta_c=0.5, beta_f=1.0)
    torch.testing.assert_close(out.losses["loss_hier_kl"], kl)
    # the weights are settings; a zero weight drops its term
    torch.manual_seed(1)
    reweighted = ReALADHead(**SMALL, lambda_sim=2.0, lambda_plan=0.0).eval()(**x)
    torch.testing.assert_close(reweighted.losses["loss_sim"], 2 * out.losses["loss_sim"])
    assert "loss_plan" not in reweighted.losses


@pytest.mark.parametrize("use_sri,use_tri,use_htd", TABLE_3)
def test_table_3_ablations_run_alike_and_train_every_parameter(use_sri, use_tri, use_htd):
    torch.manual_seed(2)
    head = ReALADHead(**SMALL, use_sri=use_sri, use_tri=use_tri, use_htd=use_htd)
    assert (head.sri is not None, head.tri is not None) == (use_sri, use_tri)
    out = head(**batch())  # every row takes the same inputs; a module switched off ignores its own
    want = {"loss_plan"} | ({"loss_sim", "loss_gt_recon"} if use_sri else set()) | (
        {"loss_coarse", "loss_hier_kl"} if use_htd else set())
    assert set(out.losses) == want
    assert (out.coarse is None) == (not use_htd) and out.fine.shape == (6, 6, 2)
    out.loss.backward()
    names = [n for n, _ in head.named_parameters()]
    assert names, "no parameters"
    dead = [n for n, p in head.named_parameters() if p.grad is None or not p.grad.any()]
    assert dead == []
    if not use_htd:
        first = head.decoder.mlp[0]
        assert first.in_features == 32 + (32 if use_tri else 0)  # [f_ego; g_reactive; g_regulatory]


def test_gradients_reach_every_parameter_of_the_default_head():
    torch.manual_seed(3)
    head = ReALADHead()
    x = batch(b=4, query_dim=256, text_dim=384)
    head(**x).loss.backward()
    dead = [n for n, p in head.named_parameters() if p.grad is None or not p.grad.any()]
    assert dead == []
    assert sum(p.numel() for p in head.parameters()) == 2_974_064  # docs/planner.md gives the breakdown


def test_determinism_under_a_seed():
    def run():
        torch.manual_seed(4)
        head = ReALADHead(**SMALL, inference="sample")
        out = head(**batch())  # training: draws from the future distributions
        out.loss.backward()
        head.eval()
        sampled = head(**batch()).fine
        return out, [p.grad.clone() for p in head.parameters()], sampled

    (a, grads_a, s_a), (b, grads_b, s_b) = run(), run()
    assert torch.equal(a.fine, b.fine) and torch.equal(a.coarse, b.coarse) and torch.equal(s_a, s_b)
    assert all(torch.equal(a.losses[k], b.losses[k]) for k in a.losses)
    assert all(torch.equal(ga, gb) for ga, gb in zip(grads_a, grads_b))


def test_inject_then_decode_is_forward_and_absent_frames_are_masked():
    torch.manual_seed(5)
    head = ReALADHead(**SMALL).eval()
    x = batch()
    present = torch.tensor([True, True, False, True, False, True])
    out = head(**x, present=present)
    q, f_strategy = head.inject(x["ego"], x["strategy_emb"], present)
    torch.testing.assert_close(q[~present], x["ego"][~present])
    again = head.decode(q, x["command_onehot"], x["gt_traj"], f_strategy=f_strategy, present=present)
    torch.testing.assert_close(again.fine, out.fine)
    f_gt = head.sri.encode_gt(x["gt_traj"])
    torch.testing.assert_close(out.losses["loss_sim"], similarity_loss(f_strategy[present], f_gt[present]))
    with pytest.raises(PlannerError, match="f_strategy"):
        head.decode(q, x["command_onehot"], x["gt_traj"])


def test_a_host_with_other_widths_calls_inject_and_decode():
    torch.manual_seed(6)
    head = ReALADHead(**SMALL, ego_dim=48, gru_init="linear", gru_hidden=16)
    assert head.gt_to_ego.in_features == 32 and head.gt_to_ego.out_features == 48
    x = batch()
    q, f_strategy = head.inject(x["ego"], x["strategy_emb"])
    ego_feat = torch.cat([q, q[..., :16]], dim=-1)  # the host's own layers, 32 -> 48
    out = head.decode(ego_feat, x["command_onehot"], x["gt_traj"], f_strategy=f_strategy)
    assert out.fine.shape == (6, 6, 2)
    out.loss.backward()
    with pytest.raises(PlannerError, match="ego_dim"):
        head(**x)


def test_several_modes_train_the_masked_mode_only():
    torch.manual_seed(7)
    head = ReALADHead(**SMALL, num_modes=3, use_htd=False, use_sri=False)
    x = batch()
    mode_mask = torch.nn.functional.one_hot(torch.tensor([0, 1, 2, 0, 1, 2]), 3)
    out = head(**x, mode_mask=mode_mask, gt_mask=torch.ones(6, 6))
    assert out.fine.shape == (6, 3, 6, 2)
    out.fine.retain_grad()
    out.loss.backward()
    touched = out.fine.grad.abs().sum(dim=(2, 3)) > 0
    assert torch.equal(touched, mode_mask.bool())
    with pytest.raises(PlannerError, match="mode_mask"):
        head(**x)


def test_settings_are_checked_when_built():
    with pytest.raises(PlannerError, match=r"unknown settings \['latent'\]"):
        ReALADHead(latent=8)
    with pytest.raises(PlannerError, match="horizon=8"):
        ReALADHead(horizon=8)
    assert ReALADHead(**SMALL, horizon=8, use_htd=False).decoder.horizon == 8
    with pytest.raises(PlannerError, match="query_dim must be a positive integer"):
        ReALADConfig(query_dim=0)
    with pytest.raises(PlannerError, match="gru_init"):
        ReALADConfig(gru_init="zeros")
    with pytest.raises(PlannerError, match="stream_inputs must be one of"):
        ReALADConfig(stream_inputs="commands")
    assert ReALADHead(**SMALL, stream_inputs="latent+commands").decoder.fine_stream.context_dim == SMALL.get("command_dim", 16)
    with pytest.raises(PlannerError, match="lambda_kl"):
        ReALADConfig(lambda_kl=-1.0)
    base = ReALADConfig(**SMALL)
    assert ReALADHead(base, use_tri=False).config == ReALADConfig(**SMALL, use_tri=False)


def test_bad_inputs_get_one_clear_line():
    torch.manual_seed(8)
    head = ReALADHead(**SMALL)
    x = batch()
    with pytest.raises(PlannerError, match="strategy embedding"):
        head(x["ego"], None, x["command_onehot"])
    with pytest.raises(PlannerError, match="command one-hot"):
        head(x["ego"], x["strategy_emb"], None)
    with pytest.raises(PlannerError, match=r"\(6, 6, 2\) \(per-step offsets\), got \(6, 12\)"):
        head(**{**x, "gt_traj": x["gt_traj"].flatten(1)})
    with pytest.raises(PlannerError, match="ego feature"):
        head.decode(torch.randn(6, 2, 32), x["command_onehot"])


def test_trains_to_a_lower_loss_on_a_tiny_fixed_batch():
    torch.manual_seed(9)
    head = ReALADHead(**SMALL)
    x = batch(b=8)
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    history = []
    for _ in range(50):
        opt.zero_grad()
        out = head(**x)
        out.loss.backward()
        opt.step()
        history.append({k: v.item() for k, v in out.losses.items()} | {"total": out.loss.item()})
    first, last = history[0], history[-1]
    assert last["total"] < 0.5 * first["total"], history[::10]
    assert last["loss_plan"] < 0.5 * first["loss_plan"], history[::10]  # not only the KL and L_sim falling
    head.eval()
    planned = torch.linalg.vector_norm(head(**x).fine.cumsum(1) - x["gt_traj"].cumsum(1), dim=-1).mean()
    standing = torch.linalg.vector_norm(x["gt_traj"].cumsum(1), dim=-1).mean()
    assert planned < 0.5 * standing  # what inference plans (the current means) fits too, not only the training draws

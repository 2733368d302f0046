"""planner.losses against independent computations: a Bezier example worked by hand, torch.distributions'
KL of two Normals, torch's cosine similarity, L1 and Euclidean norms written out."""
import pytest
import torch
import torch.nn.functional as F
from torch.distributions import Normal, kl_divergence

from planner.errors import PlannerError
from planner.losses import (
    bezier_basis,
    coarse_trajectory_gt,
    displacement_loss,
    gaussian_kl,
    hier_kl,
    similarity_loss,
    trajectory_l1,
)
from schemas.errors import RealadError

# A trajectory worked by hand. Offsets x: 1 each step, so the absolute x is 1, 2, 3, 4, 5, 6 and the control
# points P1, P3, P4, P6 have x = 1, 3, 4, 6. Offsets y: 0, 0, 1, 0, 0, 1, absolute y 0, 0, 1, 1, 1, 2, controls
# y = 0, 1, 1, 2. The cubic Bernstein weights (1-t)^3, 3t(1-t)^2, 3t^2(1-t), t^3 are
#   t = 0.2: 0.512, 0.384, 0.096, 0.008      t = 0.4: 0.216, 0.432, 0.288, 0.064
#   t = 0.6: 0.064, 0.288, 0.432, 0.216      t = 0.8: 0.008, 0.096, 0.384, 0.512
# and t = 0 / 1 give the first / last control point. So the curve's x is
#   1, 0.512 + 1.152 + 0.384 + 0.048 = 2.096, 0.216 + 1.296 + 1.152 + 0.384 = 3.048,
#   0.064 + 0.864 + 1.728 + 1.296 = 3.952, 0.008 + 0.288 + 1.536 + 3.072 = 4.904, 6
# and its y is
#   0, 0.384 + 0.096 + 0.016 = 0.496, 0.432 + 0.288 + 0.128 = 0.848, 0.288 + 0.432 + 0.432 = 1.152,
#   0.096 + 0.384 + 1.024 = 1.504, 2
# which, back to offsets (the first point from the origin, then differences), is:
HAND_OFFSETS = [[1, 0], [1, 0], [1, 1], [1, 0], [1, 0], [1, 1]]
HAND_COARSE = [[1.0, 0.0], [1.096, 0.496], [0.952, 0.352], [0.904, 0.304], [0.952, 0.352], [1.096, 0.496]]


def test_bernstein_weights_are_the_hand_ones():
    want = torch.tensor([[1, 0, 0, 0], [0.512, 0.384, 0.096, 0.008], [0.216, 0.432, 0.288, 0.064],
                         [0.064, 0.288, 0.432, 0.216], [0.008, 0.096, 0.384, 0.512], [0, 0, 0, 1]], dtype=torch.float64)
    torch.testing.assert_close(bezier_basis(dtype=torch.float64), want)


def test_coarse_gt_matches_the_hand_worked_example():
    got = coarse_trajectory_gt(torch.tensor(HAND_OFFSETS, dtype=torch.float64))
    torch.testing.assert_close(got, torch.tensor(HAND_COARSE, dtype=torch.float64))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64, torch.bfloat16])
def test_coarse_gt_shapes_dtypes_and_endpoints(dtype):
    offsets = torch.randn(3, 4, 6, 2, generator=torch.Generator().manual_seed(0)).to(dtype)
    coarse = coarse_trajectory_gt(offsets)
    assert coarse.shape == (3, 4, 6, 2) and coarse.dtype == dtype
    tol = dict(atol=5e-2, rtol=5e-2) if dtype == torch.bfloat16 else {}
    absolute, smooth = offsets.cumsum(-2), coarse.cumsum(-2)
    torch.testing.assert_close(smooth[..., 0, :], absolute[..., 0, :], **tol)  # starts at P1
    torch.testing.assert_close(smooth[..., -1, :], absolute[..., -1, :], **tol)  # ends at P6
    # every batch element is the hand example's map applied alone
    flat = coarse_trajectory_gt(offsets.reshape(-1, 6, 2)).reshape(3, 4, 6, 2)
    torch.testing.assert_close(flat, coarse)


def test_coarse_gt_refuses_other_shapes_and_integers():
    with pytest.raises(PlannerError, match=r"\(\.\.\., 6, 2\), got \(8, 2\)"):
        coarse_trajectory_gt(torch.zeros(8, 2))
    with pytest.raises(RealadError, match="floating-point"):
        coarse_trajectory_gt(torch.zeros(6, 2, dtype=torch.int64))


def _normals(seed, shape=(5, 7)):
    g = torch.Generator().manual_seed(seed)
    mu = torch.randn(shape, generator=g, dtype=torch.float64)
    return mu, 0.5 * torch.randn(shape, generator=g, dtype=torch.float64)


def test_gaussian_kl_is_torch_distributions_kl_of_normals():
    (mu_p, ls_p), (mu_q, ls_q) = _normals(1), _normals(2)
    want = kl_divergence(Normal(mu_p, ls_p.exp()), Normal(mu_q, ls_q.exp())).sum(-1)
    torch.testing.assert_close(gaussian_kl(mu_p, ls_p, mu_q, ls_q), want)
    torch.testing.assert_close(gaussian_kl(mu_p, ls_p, mu_p, ls_p), torch.zeros(5, dtype=torch.float64))


def test_hier_kl_is_the_papers_weighted_two_level_kl_curr_to_fut():
    (mu_cc, ls_cc), (mu_fc, ls_fc), (mu_cf, ls_cf), (mu_ff, ls_ff) = (_normals(s) for s in range(4))
    kl_c = kl_divergence(Normal(mu_cc, ls_cc.exp()), Normal(mu_fc, ls_fc.exp())).sum(-1).mean()
    kl_f = kl_divergence(Normal(mu_cf, ls_cf.exp()), Normal(mu_ff, ls_ff.exp())).sum(-1).mean()
    got = hier_kl((mu_cc, mu_cf), (ls_cc, ls_cf), (mu_fc, mu_ff), (ls_fc, ls_ff), beta_c=0.5, beta_f=1.0)
    torch.testing.assert_close(got, 0.5 * kl_c + 1.0 * kl_f)
    # the paper's direction, KL(current || future), not GenAD's reverse
    reverse = kl_divergence(Normal(mu_fc, ls_fc.exp()), Normal(mu_cc, ls_cc.exp())).sum(-1).mean()
    assert not torch.isclose(kl_c, reverse)
    with pytest.raises(PlannerError, match="pairs"):
        hier_kl((mu_cc,), (ls_cc,), (mu_fc,), (ls_fc,))


def test_similarity_loss_is_one_minus_cosine():
    g = torch.Generator().manual_seed(3)
    a, b = torch.randn(6, 16, generator=g), torch.randn(6, 16, generator=g)
    cos = F.cosine_similarity(a, b, dim=-1)
    torch.testing.assert_close(similarity_loss(a, b), (1 - cos).mean())
    present = torch.tensor([1, 0, 1, 1, 0, 0])
    torch.testing.assert_close(similarity_loss(a, b, present), (1 - cos[[0, 2, 3]]).mean())
    torch.testing.assert_close(similarity_loss(a, 3 * a), torch.tensor(0.0), atol=1e-6, rtol=0)
    with pytest.raises(PlannerError, match="one shape"):
        similarity_loss(a, b[:, :8])


def test_displacement_and_l1_losses_written_out():
    g = torch.Generator().manual_seed(4)
    pred, gt = torch.randn(4, 6, 2, generator=g), torch.randn(4, 6, 2, generator=g)
    dist = ((pred[..., 0] - gt[..., 0]) ** 2 + (pred[..., 1] - gt[..., 1]) ** 2).sqrt()
    torch.testing.assert_close(displacement_loss(pred, gt), dist.mean())
    torch.testing.assert_close(trajectory_l1(pred, gt), F.l1_loss(pred, gt))
    mask = torch.ones(4, 6)
    mask[:, 4:] = 0
    torch.testing.assert_close(displacement_loss(pred, gt, mask), dist[:, :4].mean())
    torch.testing.assert_close(trajectory_l1(pred, gt, mask), F.l1_loss(pred[:, :4], gt[:, :4]))
    with pytest.raises(PlannerError, match=r"\(\.\.\., T, 2\)"):
        trajectory_l1(pred, gt[:, :5])


def test_displacement_loss_has_a_finite_gradient_at_zero_error():
    pred = torch.zeros(2, 6, 2, requires_grad=True)
    displacement_loss(pred, torch.zeros(2, 6, 2)).backward()
    assert torch.isfinite(pred.grad).all()

"""Analytic checks of the losses with descriptors that identify each location uniquely."""

import math

import pytest
import torch
import torch.nn.functional as F

from cyclecorr.losses import CombinedLoss, CycleLoss, DistributionalLoss, IdenticalViewLoss, create_loss
from cyclecorr.losses.cycle import quantile_keep_mask
from cyclecorr.ops import correspondence as C

S = 8  # stride of the descriptor maps


def world(h=20, w=24, d=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    return F.normalize(torch.randn(1, d, h, w, generator=g), dim=1)


def crop(desc, dx, dy, h=12, w=16):
    """A view whose cell (i, j) shows world cell (i + dx, j + dy): a pure shift of 8*d pixels."""
    return desc[:, :, dy : dy + h, dx : dx + w]


def views(batch=2):
    """A, A^ and B as shifted windows of one world: A^ = A shifted by (2, 1) cells, B by (3, 4)."""
    wd = world()
    a, ahat, b = crop(wd, 2, 2), crop(wd, 4, 3), crop(wd, 5, 6)

    def rep(t):
        return t.expand(batch, -1, -1, -1).contiguous()

    return rep(a), rep(ahat), rep(b)


def points_in_overlap(n=50, seed=1, batch=2):
    """Cell-centre points of A that are visible in A^ and B (all three windows overlap)."""
    g = torch.Generator().manual_seed(seed)
    cells = torch.stack(
        [torch.randint(3, 11, (batch, n), generator=g), torch.randint(4, 8, (batch, n), generator=g)], -1
    )
    return C.cell_to_pixel(cells.float(), S)


def shift_px(points, dx_cells, dy_cells):
    return points - torch.tensor([dx_cells * S, dy_cells * S], dtype=points.dtype)


def test_identical_view_error_is_zero_with_right_warp_and_large_with_wrong():
    a, ahat, _ = views()
    pa = points_in_overlap()
    pahat = shift_px(pa, 2, 1)  # a world cell seen at A(i) is at A^(i - 2)
    valid = torch.ones(pa.shape[:2], dtype=torch.bool)
    loss = IdenticalViewLoss()
    out = loss({"desc_a": a, "desc_ahat": ahat, "points_a": pa, "points_ahat": pahat, "valid": valid})
    assert out.diagnostics["error"] < 0.05 and float(out.loss) < 0.05
    wrong = loss({"desc_a": a, "desc_ahat": ahat, "points_a": pa, "points_ahat": pa, "valid": valid})
    assert wrong.diagnostics["error"] > 15  # the true shift is sqrt(16^2 + 8^2) = 17.9 px


def test_cycle_error_is_zero_with_right_warp_and_large_with_wrong():
    a, ahat, b = views()
    pa = points_in_overlap()
    pahat = shift_px(pa, 2, 1)
    valid = torch.ones(pa.shape[:2], dtype=torch.bool)
    data = {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa, "points_ahat": pahat, "valid": valid}
    out = CycleLoss()(data)
    assert out.diagnostics["error_all"] < 0.05
    assert out.diagnostics["variance"] < 1e-3  # confident everywhere: unique descriptors
    data["points_ahat"] = shift_px(pa, -1, 3)
    assert CycleLoss()(data).diagnostics["error_all"] > 20


def test_cycle_points_without_correspondence_get_large_variance():
    """Points of A that B does not show have spread-out matches: larger X, dropped first."""
    a, ahat, _ = views(batch=1)
    b = world(seed=7)[:, :, :12, :16]  # unrelated content
    b[:, :, :, :8] = a[:, :, :, 8:]  # left half of B shows the right half of A
    pa = C.cell_to_pixel(torch.tensor([[[x, 5] for x in range(16)]], dtype=torch.float32), S)
    data = {
        "desc_a": a, "desc_b": b.contiguous(), "desc_ahat": ahat,
        "points_a": pa, "points_ahat": shift_px(pa, 2, 1), "valid": torch.ones(1, 16, dtype=torch.bool),
    }
    out = CycleLoss({"quantile": 0.5})(data)
    keep = out.per_point["keep"][0]
    assert keep[8:].all() and not keep[:8].any()


@pytest.mark.parametrize("q", [0.1, 0.35, 0.7, 1.0])
def test_quantile_drop_keeps_exactly_ceil_qn_lowest(q):
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 100, generator=g)
    valid = torch.ones(3, 100, dtype=torch.bool)
    valid[1, :40] = False  # 60 valid points in row 1
    keep = quantile_keep_mask(x, valid, q)
    for row, n_valid in zip(range(3), [100, 60, 100]):
        k = math.ceil(round(q * n_valid, 6))
        assert int(keep[row].sum()) == k
        kept, dropped = x[row][keep[row]], x[row][valid[row] & ~keep[row]]
        if len(dropped):
            assert kept.max() <= dropped.min()
    assert not (keep & ~valid).any()


def test_variance_weights_are_one_over_one_plus_x_and_carry_no_gradient():
    torch.manual_seed(0)
    a = F.normalize(torch.randn(1, 16, 6, 8), dim=1).requires_grad_(True)
    b = F.normalize(torch.randn(1, 16, 6, 8), dim=1).requires_grad_(True)
    ahat = F.normalize(torch.randn(1, 16, 6, 8), dim=1).requires_grad_(True)
    pa = torch.rand(1, 30, 2) * torch.tensor([63.0, 47.0])
    pahat = torch.rand(1, 30, 2) * torch.tensor([63.0, 47.0])
    data = {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa, "points_ahat": pahat,
            "valid": torch.ones(1, 30, dtype=torch.bool)}
    loss = CycleLoss({"temperature": 0.3})
    out = loss(data)
    pp = out.per_point
    assert torch.allclose(pp["weights"], 1 / (1 + pp["variance"]))
    assert not pp["variance"].requires_grad and not pp["weights"].requires_grad
    grads = torch.autograd.grad(out.loss, [a, b, ahat])

    # The same loss with the weights as constants must give the same gradient; letting the
    # gradient flow through the variances must give a different one.
    def recompute(detach: bool):
        q = C.sample_descriptors(a, pa, S)
        to_b = C.match_distribution(q, b, S, 0.3)
        to_ahat = C.match_distribution(C.expected_descriptor(to_b.prob, b), ahat, S, 0.3)
        err = (to_ahat.mean - pahat).norm(dim=-1)
        x = (to_b.var.sum(-1) + to_ahat.var.sum(-1)) / S**2
        x = x.detach() if detach else x
        keep = pp["keep"].float()
        return (err / (1 + x) * keep).sum() / keep.sum()

    ref = torch.autograd.grad(recompute(True), [a, b, ahat])
    leak = torch.autograd.grad(recompute(False), [a, b, ahat])
    for g, r in zip(grads, ref):
        assert torch.allclose(g, r, atol=1e-6)
    assert any(not torch.allclose(r, lk, atol=1e-6) for r, lk in zip(ref, leak))


def test_switches_turn_off_drop_and_scaling():
    a, ahat, b = views(batch=1)
    pa = points_in_overlap(n=20, batch=1)
    data = {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa, "points_ahat": pa,
            "valid": torch.ones(1, 20, dtype=torch.bool)}
    plain = CycleLoss({"quantile_drop": False, "variance_scaling": False})(data)
    assert plain.diagnostics["kept_fraction"] == 1.0 and plain.diagnostics["weight"] == 1.0
    assert math.isclose(float(plain.loss), plain.diagnostics["error"], rel_tol=1e-6)
    dropped = CycleLoss({"variance_scaling": False})(data)
    assert math.isclose(dropped.diagnostics["kept_fraction"], 7 / 20, rel_tol=1e-6)


def test_combined_is_cycle_plus_lambda_identical():
    a, ahat, b = views()
    pa = points_in_overlap()
    data = {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa, "points_ahat": shift_px(pa, 0, 2),
            "valid": torch.ones(pa.shape[:2], dtype=torch.bool)}
    comb = CombinedLoss()(data)
    cyc, ident = CycleLoss()(data), IdenticalViewLoss()(data)
    assert torch.allclose(comb.loss, cyc.loss + 0.1 * ident.loss)
    assert "cycle/kept_fraction" in comb.diagnostics and "identical/error" in comb.diagnostics
    # Sub-loss options pass through.
    half = CombinedLoss({"weight_identical": 0.5, "cycle": {"quantile": 1.0}, "identical": {"temperature": 0.1}})(data)
    assert half.diagnostics["cycle/kept_fraction"] == 1.0


def test_distributional_sum_and_mean_and_registry():
    a, ahat, _ = views(batch=1)
    pa = points_in_overlap(n=10, batch=1)
    data = {"desc_a": a, "desc_b": ahat, "points_a": pa, "points_b": pa, "valid": torch.ones(1, 10, dtype=torch.bool)}
    mean = DistributionalLoss()(data).loss
    total = DistributionalLoss({"reduction": "sum"})(data).loss
    assert torch.allclose(total, mean * 10)
    assert isinstance(create_loss("cycle+identical"), CombinedLoss)
    with pytest.raises(ValueError, match="unknown loss"):
        create_loss("triplet")
    with pytest.raises(KeyError, match="unknown configuration key"):
        CycleLoss({"quantil": 0.3})
    with pytest.raises(KeyError, match="needs data keys"):
        CycleLoss()({"desc_a": a})


def test_distributional_reports_per_point_values():
    a, ahat, _ = views(batch=1)
    pa = points_in_overlap(n=10, batch=1)
    valid = torch.ones(1, 10, dtype=torch.bool)
    valid[0, :3] = False
    out = DistributionalLoss()({"desc_a": a, "desc_b": ahat, "points_a": pa, "points_b": pa, "valid": valid})
    assert torch.equal(out.per_point["keep"], valid)
    assert out.per_point["variance"].shape == (1, 10) and not out.per_point["variance"].requires_grad


def static_shortcut_views(batch=2, h=6, w=8, d=32, seed=3):
    """A = A^ (identity warp). B repeats A's descriptors everywhere (the static scene at the same
    position) except a foreground window in the bottom-right corner that holds other descriptors."""
    g = torch.Generator().manual_seed(seed)
    a = F.normalize(torch.randn(batch, d, h, w, generator=g), dim=1)
    b = a.clone()
    b[:, :, 4:, 6:] = F.normalize(torch.randn(batch, d, 2, 2, generator=g), dim=1)
    fg_b = torch.zeros(batch, h, w, dtype=torch.bool)
    fg_b[:, 4:, 6:] = True
    points = C.cell_to_pixel(torch.tensor([[0, 0], [1, 2], [3, 1], [2, 3]]).float(), S).expand(batch, -1, -1)
    valid = torch.ones(batch, 4, dtype=torch.bool)
    return {"desc_a": a, "desc_ahat": a, "desc_b": b, "points_a": points, "points_ahat": points, "valid": valid,
            "foreground_b": fg_b}


def test_foreground_cycle_closes_the_static_shortcut():
    """Unrestricted, every point cycles through B's copy of the static scene at its own position
    (error ~0). With the foreground cycle, foreground points must go through B's foreground."""
    data = static_shortcut_views()
    conf = {"quantile_drop": False, "variance_scaling": False}
    loss = CycleLoss(conf, stride=S)
    plain = loss({k: v for k, v in data.items() if k != "foreground_b"})
    assert plain.per_point["errors"].max() < 0.5
    on_fg = torch.tensor([[True, True, False, False]]).expand(2, -1)
    out = loss({**data, "on_foreground": on_fg})
    errors = out.per_point["errors"]
    assert errors[:, 2:].max() < 0.5  # background points keep the whole of B
    assert errors[:, :2].min() > 2.0  # the shortcut is gone for foreground points
    assert out.diagnostics["restricted_fraction"] == pytest.approx(0.5)
    # No foreground in B: nothing to restrict to, every point keeps all cells.
    empty = loss({**data, "foreground_b": torch.zeros_like(data["foreground_b"]), "on_foreground": on_fg})
    assert torch.allclose(empty.per_point["errors"], plain.per_point["errors"])
    assert empty.diagnostics["restricted_fraction"] == 0.0
    with pytest.raises(KeyError, match="on_foreground"):
        loss(data)
    with pytest.raises(ValueError, match="foreground_b"):
        loss({**data, "foreground_b": data["foreground_b"][:, :3], "on_foreground": on_fg})

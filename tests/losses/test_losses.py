"""Analytic checks of the losses with descriptors that identify each location uniquely."""

import math

import pytest
import torch
import torch.nn.functional as F

from cyclecorr.losses import LOSSES, CombinedLoss, CycleLoss, DistributionalLoss, IdenticalViewLoss, create_loss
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


def known_variance_cycle():
    """Two images of 23 points in A whose summed variances are known by construction: B shows the
    content of a chosen set of A's cells (copied in at the same cells: a peaked match, X ~ 0) and
    nothing else of A (a spread match over B, X > 1 cell^2). Image 0: 9 such sharp
    points among 23 valid ones (ceil(0.35 * 23) = 9); image 1: 10 sharp points, 3 of them invalid,
    so 7 among 20 valid ones (ceil(0.35 * 20) = 7). The sharp points' targets in A^ are their true
    locations moved by 1, 2, ... px along x: those errors, summed over exactly the sharp set, are
    the loss."""
    wd = world()
    a, ahat = crop(wd, 2, 2), crop(wd, 4, 3)  # A cell (x, y) is A^ cell (x - 2, y - 1)
    grid = [(x, y) for y in range(4, 8) for x in range(3, 11)]  # 32 cells inside A^
    cells = torch.tensor([grid[k] for k in range(0, 32) if k % 4 != 3][:23])  # 23 distinct cells
    sharp = [[0, 3, 4, 8, 11, 12, 16, 19, 22], [1, 2, 5, 6, 9, 13, 14, 17, 20, 21]]
    invalid = [2, 9, 17]  # image 1: three of its sharp points are invalid
    pa = C.cell_to_pixel(cells.float(), S)
    descs_b, targets, valid = [], [], torch.ones(2, 23, dtype=torch.bool)
    valid[1, invalid] = False
    for image in range(2):
        b = world(seed=7 + image)[:, :, :12, :16].clone()  # unrelated to A
        target = shift_px(pa, 2, 1).clone()
        for rank, k in enumerate(sharp[image]):
            x, y = cells[k].tolist()
            b[:, :, y, x] = a[:, :, y, x]
            target[k, 0] += rank + 1.0  # error rank + 1 px
        descs_b.append(b)
        targets.append(target)
    data = {"desc_a": a.expand(2, -1, -1, -1).contiguous(), "desc_b": torch.cat(descs_b),
            "desc_ahat": ahat.expand(2, -1, -1, -1).contiguous(), "points_a": pa.expand(2, -1, -1).contiguous(),
            "points_ahat": torch.stack(targets), "valid": valid}
    kept = torch.zeros(2, 23, dtype=torch.bool)
    kept[0, sharp[0]] = True
    kept[1, [k for k in sharp[1] if k not in invalid]] = True
    errors = torch.zeros(2, 23)
    for image in range(2):
        for rank, k in enumerate(sharp[image]):
            errors[image, k] = rank + 1.0
    return data, kept, errors


def test_the_kept_points_are_exactly_the_35_percent_of_smallest_summed_variance():
    data, kept, errors = known_variance_cycle()
    assert int(kept[0].sum()) == math.ceil(0.35 * 23) == 9 and int(kept[1].sum()) == math.ceil(0.35 * 20) == 7
    total = CycleLoss({"variance_scaling": False, "reduction": "sum"})(data)
    x = total.per_point["variance"]
    assert float(x[kept].max()) < 0.01 and float(x[~kept & data["valid"]].min()) > 1  # the construction holds
    assert torch.equal(total.per_point["keep"], kept)
    # the hand-computed loss over exactly those points: image 0 errors 1..9, image 1 the valid ones of 1..10
    by_hand = sum(range(1, 10)) + sum(r + 1 for r, k in enumerate([1, 2, 5, 6, 9, 13, 14, 17, 20, 21])
                                      if k not in (2, 9, 17))
    assert by_hand == float(errors[kept].sum()) == 45 + 40
    assert math.isclose(float(total.loss), by_hand, rel_tol=1e-3)
    mean = CycleLoss({"variance_scaling": False})(data)
    assert math.isclose(float(mean.loss), by_hand / 16, rel_tol=1e-3)
    assert math.isclose(mean.diagnostics["kept_fraction"], 16 / 43, rel_tol=1e-6)
    # variance scaling weighs exactly those points' errors by 1 / (1 + X)
    scaled = CycleLoss()(data)
    assert torch.equal(scaled.per_point["keep"], kept)
    assert math.isclose(float(scaled.loss), float((errors / (1 + x))[kept].sum()) / 16, rel_tol=1e-3)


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


def combined_data(n=20, offset=(3.0, 4.0)):
    """Two images of ``n`` points whose cycle and identical-view errors are all ``|offset|`` (5 px):
    the target in A^ is the true location moved by ``offset``, and the peaked distributions
    (tau = 0.03, unique descriptors) predict the true location, with variances ~0 (weights ~1)."""
    a, ahat, b = views()
    pa = points_in_overlap(n=n)
    return {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa,
            "points_ahat": shift_px(pa, 2, 1) + torch.tensor(offset), "valid": torch.ones(pa.shape[:2], dtype=torch.bool)}


def test_combined_weighs_the_paper_sums_with_lambda():
    # 2 images x 20 points, every error 5 px: the cycle keeps ceil(0.35 * 20) = 7 points per image.
    # Paper: L_cycle = 14 * 5 = 70, L_identical = 40 * 5 = 200; (70 + 0.1 * 200) / 40 = 2.25.
    data = combined_data()
    comb = CombinedLoss()(data)
    assert math.isclose(float(comb.loss), 2.25, rel_tol=1e-5)
    assert math.isclose(comb.diagnostics["cycle_term"], 70 / 40, rel_tol=1e-5)
    assert math.isclose(comb.diagnostics["identical_term"], 0.1 * 200 / 40, rel_tol=1e-5)
    assert "cycle/kept_fraction" in comb.diagnostics and "identical/error" in comb.diagnostics
    # Each term's own mean (the former reduction) gives 5 + 0.1 * 5: lambda acts like 0.1 * 0.35.
    legacy = CombinedLoss({"reduction": "per_term_mean"})(data)
    assert math.isclose(float(legacy.loss), 5.5, rel_tol=1e-5)
    assert math.isclose(float(CombinedLoss({"reduction": "sum"})(data).loss), 70 + 0.1 * 200, rel_tol=1e-5)
    # The paper's combination is the sum form divided by one count (N = 40), whatever lambda.
    for lam in (0.0, 0.035, 0.1, 0.3, 1.0):
        mean = CombinedLoss({"weight_identical": lam})(data).loss
        total = CombinedLoss({"weight_identical": lam, "reduction": "sum"})(data).loss
        assert math.isclose(float(mean), (70 + lam * 200) / 40, rel_tol=1e-5)
        assert torch.allclose(total, mean * 40, rtol=1e-5)


def test_changing_lambda_moves_the_loss_by_exactly_lambda_times_the_identical_mean():
    data = combined_data()
    ident = IdenticalViewLoss()(data).loss  # mean over the 40 valid points: 5 px
    base = CombinedLoss({"weight_identical": 0.1})(data).loss
    for lam in (0.0, 0.3, 1.0):
        moved = CombinedLoss({"weight_identical": lam})(data).loss
        assert torch.allclose(moved - base, (lam - 0.1) * ident, atol=1e-5)
    assert math.isclose(float(CombinedLoss({"weight_identical": 0.0})(data).loss), 70 / 40, rel_tol=1e-5)


def test_combined_gradient_is_the_paper_sums_over_n():
    data = combined_data()
    n = float(data["valid"].sum())

    def grads(loss_fn):
        leaves = {k: data[k].clone().requires_grad_(True) for k in ("desc_a", "desc_b", "desc_ahat")}
        loss = loss_fn({**data, **leaves})
        return torch.autograd.grad(loss, list(leaves.values()), allow_unused=True)

    for lam in (0.1, 1.0):
        got = grads(lambda d, lam=lam: CombinedLoss({"weight_identical": lam})(d).loss)
        want = grads(lambda d, lam=lam: (CycleLoss({"reduction": "sum"})(d).loss
                                         + lam * IdenticalViewLoss({"reduction": "sum"})(d).loss) / n)
        for g, w in zip(got, want):
            if w is None:
                assert g is None or torch.count_nonzero(g) == 0
            else:
                assert g is not None and torch.allclose(g, w, atol=1e-6)
        # The identical term's gradient carries lambda: its share scales with lambda exactly.
        cyc_only = grads(lambda d: CycleLoss({"reduction": "sum"})(d).loss / n)
        ident_only = grads(lambda d: IdenticalViewLoss({"reduction": "sum"})(d).loss / n)
        g_ahat = got[2] - cyc_only[2]
        assert torch.allclose(g_ahat, lam * ident_only[2], atol=1e-6)
        assert float(ident_only[2].abs().sum()) > 0


# Each sub-loss setting, on a softer temperature so that variance weights and units matter.
SOFT = {"cycle": {"temperature": 0.1}, "identical": {"temperature": 0.1}}


@pytest.mark.parametrize("part,setting", [
    ("cycle", {"quantile": 0.6}),
    ("cycle", {"quantile_drop": False}),
    ("cycle", {"variance_scaling": False}),
    ("cycle", {"variance_unit": "pixels"}),
    ("cycle", {"temperature": 0.2}),
    ("identical", {"temperature": 0.2}),
])
def test_combined_passes_each_sub_loss_setting_to_its_sub_loss(part, setting):
    data = combined_data()
    n = float(data["valid"].sum())
    conf = {k: dict(v) for k, v in SOFT.items()}
    conf[part].update(setting)
    comb = CombinedLoss({"weight_identical": 0.5, **conf})
    assert all(comb.cycle.conf[k] == v for k, v in conf["cycle"].items())
    assert all(comb.identical.conf[k] == v for k, v in conf["identical"].items())
    want = (CycleLoss({**conf["cycle"], "reduction": "sum"})(data).loss
            + 0.5 * IdenticalViewLoss({**conf["identical"], "reduction": "sum"})(data).loss) / n
    got = comb(data).loss
    assert torch.allclose(got, want, rtol=1e-5)
    # The setting changes the value on these inputs: a combined loss dropping it would fail above.
    default = CombinedLoss({"weight_identical": 0.5, **SOFT})(data).loss
    assert not torch.allclose(got, default, rtol=1e-3)


def test_combined_owns_the_reduction():
    with pytest.raises(ValueError, match="reduces both terms together"):
        CombinedLoss({"cycle": {"reduction": "mean"}})
    with pytest.raises(ValueError, match="reduces both terms together"):
        CombinedLoss({"identical": {"reduction": "sum"}})
    with pytest.raises(ValueError, match="unknown reduction"):
        CombinedLoss({"reduction": "max"})
    with pytest.raises(KeyError, match="unknown configuration key"):
        CombinedLoss({"cycle": {"quantil": 0.3}})


def test_training_config_reaches_the_combined_sub_losses():
    from cyclecorr.train.config import build_config
    from cyclecorr.train.module import loss_conf

    conf = build_config("cpu", [{"loss": {"name": "cycle+identical", "quantile": 0.6, "temperature": 0.2,
                                          "weight_identical": 0.3, "variance_unit": "pixels", "reduction": "sum"}}])
    loss = create_loss("cycle+identical", loss_conf(conf))
    assert loss.conf["weight_identical"] == 0.3 and loss.conf["reduction"] == "sum"
    assert loss.cycle.conf["quantile"] == 0.6 and loss.cycle.conf["variance_unit"] == "pixels"
    assert loss.cycle.conf["temperature"] == 0.2 and loss.identical.conf["temperature"] == 0.2
    data = combined_data()
    want = (CycleLoss({"quantile": 0.6, "temperature": 0.2, "variance_unit": "pixels", "reduction": "sum"})(data).loss
            + 0.3 * IdenticalViewLoss({"temperature": 0.2, "reduction": "sum"})(data).loss)
    assert torch.allclose(loss(data).loss, want, rtol=1e-5)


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


def reference_cycle(a, b, ahat, cells, tau):
    """The cycle written out independently of ``cyclecorr.ops``: points at cell centres ``cells``
    ``(B, N, 2)`` (x, y) of A; returns predicted pixels in A^ and X in stride cells squared."""
    bsz, d, h, w = a.shape
    ys, xs = torch.meshgrid(torch.arange(h, dtype=torch.float64), torch.arange(w, dtype=torch.float64), indexing="ij")
    px, py = (S * xs + (S - 1) / 2).flatten(), (S * ys + (S - 1) / 2).flatten()

    def match(query, target):  # query (D,), target (D, h, w) -> mean (2,), summed variance (pixels^2), prob
        p = torch.softmax((target.double().reshape(d, -1).T @ query.double()) / tau, dim=0)
        mx, my = (p * px).sum(), (p * py).sum()
        return torch.stack([mx, my]), (p * ((px - mx) ** 2 + (py - my) ** 2)).sum(), p

    means, xs_out = torch.zeros(bsz, cells.shape[1], 2, dtype=torch.float64), torch.zeros(bsz, cells.shape[1], dtype=torch.float64)
    for i in range(bsz):
        for n, (cx, cy) in enumerate(cells[i].long().tolist()):
            _, var_b, p = match(a[i, :, cy, cx], b[i])
            e = b[i].double().reshape(d, -1) @ p
            mean, var_ahat, _ = match(e / e.norm(), ahat[i])
            means[i, n], xs_out[i, n] = mean, (var_b + var_ahat) / S**2
    return means, xs_out


def random_cycle(seed=0, batch=1, n=30, tau=0.3):
    g = torch.Generator().manual_seed(seed)
    a, b, ahat = (F.normalize(torch.randn(batch, 16, 6, 8, generator=g), dim=1) for _ in range(3))
    cells = torch.stack([torch.randint(0, 8, (batch, n), generator=g), torch.randint(0, 6, (batch, n), generator=g)], -1)
    pa = C.cell_to_pixel(cells.float(), S)
    pahat = torch.rand(batch, n, 2, generator=g) * torch.tensor([63.0, 47.0])
    data = {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa, "points_ahat": pahat,
            "valid": torch.ones(batch, n, dtype=torch.bool)}
    return data, cells


def test_weights_and_errors_match_an_independently_computed_cycle():
    data, cells = random_cycle(batch=2)
    out = CycleLoss({"temperature": 0.3})(data)
    means, x = reference_cycle(data["desc_a"], data["desc_b"], data["desc_ahat"], cells, 0.3)
    torch.testing.assert_close(out.per_point["variance"].double(), x, rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(out.per_point["weights"].double(), 1 / (1 + x), rtol=1e-4, atol=1e-5)
    errors = (means - data["points_ahat"].double()).norm(dim=-1)
    torch.testing.assert_close(out.per_point["errors"].double(), errors, rtol=1e-4, atol=1e-4)
    assert float(x.std()) > 0.05  # the weights really differ between points


def test_reduction_mean_and_sum_as_documented():
    """mean: weighted sum over kept points / number kept; sum: the weighted sum itself."""
    data, cells = random_cycle(batch=2)
    mean = CycleLoss({"temperature": 0.3})(data)
    total = CycleLoss({"temperature": 0.3, "reduction": "sum"})(data)
    means, x = reference_cycle(data["desc_a"], data["desc_b"], data["desc_ahat"], cells, 0.3)
    keep = mean.per_point["keep"]
    weighted = ((means - data["points_ahat"].double()).norm(dim=-1) / (1 + x))[keep]
    assert int(keep.sum()) == 2 * math.ceil(0.35 * 30)
    assert math.isclose(float(total.loss), float(weighted.sum()), rel_tol=1e-4)
    assert math.isclose(float(mean.loss), float(weighted.sum()) / int(keep.sum()), rel_tol=1e-4)


def test_gradient_reaches_the_descriptors_of_b():
    """B's descriptor values are on the path A -> B -> A^: the loss has a gradient on desc_b,
    equal to a finite difference."""
    data, _ = random_cycle()
    b = data["desc_b"].clone().requires_grad_(True)
    loss = CycleLoss({"temperature": 0.3, "quantile_drop": False, "variance_scaling": False})

    def f(desc_b):
        return loss({**data, "desc_b": desc_b}).loss

    (grad,) = torch.autograd.grad(f(b), b)
    assert grad.abs().max() > 0.1 and (grad.abs().flatten(2) > 1e-6).float().mean() > 0.5
    base = data["desc_b"]
    idx = int(grad.abs().argmax())
    step = torch.zeros_like(base).flatten()
    step[idx] = 1e-2
    numeric = (f(base + step.view_as(base)) - f(base - step.view_as(base))) / 2e-2
    assert math.isclose(float(numeric), float(grad.flatten()[idx]), rel_tol=0.1)


def test_quantile_is_applied_per_image():
    """An image whose points all have small variance does not take the whole quota: each image
    keeps ceil(q N) of its own points, although a quantile over the batch would keep only image 0's."""
    a, ahat, b = views(batch=1)
    pa = points_in_overlap(n=20, batch=1)
    sharp = {"desc_a": a, "desc_b": b, "desc_ahat": ahat, "points_a": pa, "points_ahat": shift_px(pa, 2, 1)}
    blurred = {k: v.clone() for k, v in sharp.items()}
    blurred["desc_b"] = world(seed=5)[:, :, :12, :16].contiguous()  # unrelated B: spread matches
    data = {k: torch.cat([sharp[k], blurred[k]]) for k in sharp}
    data["valid"] = torch.ones(2, 20, dtype=torch.bool)
    out = CycleLoss()(data)
    x, keep = out.per_point["variance"], out.per_point["keep"]
    assert x[0].max() < x[1].min()  # every point of image 0 is more confident than any of image 1
    assert keep.sum(dim=1).tolist() == [7, 7]  # ceil(0.35 * 20) each


def test_unrelated_b_breaks_the_cycle_and_b_equal_a_closes_it():
    """At q = 1 (every point kept): B = A closes the cycle exactly; a B unrelated to A (random
    descriptors in the directions A does not use) leaves the prediction at random: a large error."""
    a, ahat, _ = views()
    a, ahat = F.pad(a, (0, 0, 0, 0, 0, 64)), F.pad(ahat, (0, 0, 0, 0, 0, 64))  # A's descriptors: dims 0-63 of 128
    pa = points_in_overlap()
    base = {"desc_a": a, "desc_ahat": ahat, "points_a": pa, "points_ahat": shift_px(pa, 2, 1),
            "valid": torch.ones(pa.shape[:2], dtype=torch.bool)}
    loss = CycleLoss({"quantile": 1.0})
    closed = loss({**base, "desc_b": a})
    g = torch.Generator().manual_seed(11)
    unrelated = F.pad(F.normalize(torch.randn(2, 64, 12, 16, generator=g), dim=1), (0, 0, 0, 0, 64, 0))
    broken = loss({**base, "desc_b": unrelated})
    assert closed.diagnostics["kept_fraction"] == 1.0 and broken.diagnostics["kept_fraction"] == 1.0
    assert closed.diagnostics["error"] < 0.05
    assert broken.diagnostics["error"] > 20  # pixels; A^ is 128 x 96
    assert broken.diagnostics["variance"] > 100 * max(closed.diagnostics["variance"], 1e-3)


def test_random_b_in_the_same_space_still_carries_the_query():
    """A known property of the soft expected descriptor: with random B descriptors in A's own
    space, the cells of B that P favours are those most similar to the query, so the expected
    descriptor keeps a component along it and the cycle nearly closes without any true
    correspondence. The loss alone cannot tell such a B from a matching one."""
    a, ahat, _ = views()
    pa = points_in_overlap()
    g = torch.Generator().manual_seed(11)
    data = {"desc_a": a, "desc_ahat": ahat, "points_a": pa, "points_ahat": shift_px(pa, 2, 1),
            "valid": torch.ones(pa.shape[:2], dtype=torch.bool),
            "desc_b": F.normalize(torch.randn(a.shape, generator=g), dim=1)}
    out = CycleLoss({"quantile": 1.0})(data)
    assert out.diagnostics["error"] < 10  # pixels, against > 20 for an unrelated subspace above


# -- every registered loss, over the dtype and device fixtures of the ops tests ------------------
def registered_loss_data(seed=3, batch=2, n=30):
    """float64 inputs every registered loss can read: random unit maps of A, A^ and B (16-D,
    6 x 8 cells), points of A at cell centres, their known places in A^ and in B."""
    g = torch.Generator().manual_seed(seed)
    a, ahat, b = (F.normalize(torch.randn(batch, 16, 6, 8, generator=g, dtype=torch.float64), dim=1) for _ in range(3))
    cells = torch.stack([torch.randint(0, 8, (batch, n), generator=g), torch.randint(0, 6, (batch, n), generator=g)], -1)
    size = torch.tensor([63.0, 47.0], dtype=torch.float64)
    valid = torch.ones(batch, n, dtype=torch.bool)
    valid[1, -5:] = False  # padded points, as the datasets give them
    return {"desc_a": a, "desc_ahat": ahat, "desc_b": b, "points_a": C.cell_to_pixel(cells.double(), S),
            "points_ahat": torch.rand(batch, n, 2, generator=g, dtype=torch.float64) * size,
            "points_b": torch.rand(batch, n, 2, generator=g, dtype=torch.float64) * size, "valid": valid}


def registered_loss_value(name, dtype, device):
    """The loss ``name`` (its registered defaults) on ``registered_loss_data`` in ``dtype`` on
    ``device``, and the gradients of the descriptor maps it reads."""
    loss = create_loss(name, stride=S)
    data = {k: v.to(device=device, dtype=dtype if v.is_floating_point() else v.dtype)
            for k, v in registered_loss_data().items()}
    maps = [k for k in loss.required_data_keys if k.startswith("desc_")]
    for key in maps:
        data[key].requires_grad_(True)
    out = loss(data)
    grads = torch.autograd.grad(out.loss, [data[k] for k in maps])
    return out, dict(zip(maps, grads))


@pytest.mark.parametrize("name", LOSSES.list())
def test_every_registered_loss_over_dtypes_and_devices(name, dtype, device):
    """Finite, with a gradient on every descriptor map the loss reads, and the value the float64
    CPU computation gives."""
    out, grads = registered_loss_value(name, dtype, device)
    assert out.loss.dim() == 0 and out.loss.device.type == device.type
    value = float(out.loss.detach())
    assert math.isfinite(value) and value > 0
    assert set(grads) >= {"desc_a"} and len(grads) >= 2  # A and the map its points are matched in
    for key, grad in grads.items():
        assert grad.dtype == dtype and torch.isfinite(grad).all(), key
        assert grad.abs().max() > 1e-6, f"{name}: no gradient reaches {key}"
    reference, reference_grads = registered_loss_value(name, torch.float64, torch.device("cpu"))
    tolerance = {torch.float32: 1e-5, torch.float64: 1e-9}[dtype]  # float32 measured: 1e-7 (values), 1e-5 (gradients)
    assert math.isclose(value, float(reference.loss.detach()), rel_tol=tolerance), (value, float(reference.loss.detach()))
    for key, grad in grads.items():
        torch.testing.assert_close(grad.cpu().double(), reference_grads[key], rtol=1e2 * tolerance,
                                   atol=1e2 * tolerance * float(reference_grads[key].abs().max()), msg=key)

"""Anchoring to the start network (anchor.weight) and the mean teacher (teacher.ema): frozen copies
of the network that train with it, sit in its checkpoints and never in its exported models."""

from __future__ import annotations

import warnings

import pytest
import torch

from cyclecorr.models import create_model, load_model
from cyclecorr.models.checkpoint import load_network_weights
from cyclecorr.train.config import build_config
from cyclecorr.train.frozen import ema_update, frozen_copy, mirrored_forward
from cyclecorr.train.module import DescriptorTrainer, anchor_distance
from cyclecorr.train.run import train

from train_helpers import conf_for, read_metrics


def column(rows, key):
    return [float(r[key]) for r in rows if r.get(key) not in (None, "")]


# -- helpers: a module stepped by hand ---------------------------------------------------------
def photos(size=(64, 80)) -> torch.Tensor:
    from skimage import data as skdata

    from cyclecorr.data.images import apply_resize, plan_resize, to_tensor

    images = [getattr(skdata, n)() for n in ("astronaut", "coffee", "chelsea", "rocket")]
    return torch.stack([to_tensor(apply_resize(p, plan_resize(p.shape[:2], size, "crop"))) for p in images])


def make_module(**sets) -> DescriptorTrainer:
    over = {"data": {"size": [64, 80]}, "sampling": {"num_points": 64}, "loss": {"name": "cycle"},
            "optim": {"lr": 1.0e-3}}
    for key, value in sets.items():
        section, name = key.split("__")
        over.setdefault(section, {})[name] = value
    torch.manual_seed(0)
    module = DescriptorTrainer(build_config("cpu", [over]))
    return module.train()


def batch_of(images: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
    return {"image_a": images[[k % 4, (k + 1) % 4]], "image_b": images[[(k + 2) % 4, (k + 3) % 4]]}


def steps(module: DescriptorTrainer, images: torch.Tensor, count: int, record=None) -> list[float]:
    """``count`` optimizer steps as Lightning takes them (training_step, backward, optimizer_step)."""
    optimizer = module.configure_optimizers()
    losses = []
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # self.log without a Trainer
        for k in range(count):
            loss = module.training_step(batch_of(images, k), k)
            loss.backward()
            module.optimizer_step(0, k, optimizer, None)
            optimizer.zero_grad(set_to_none=True)
            losses.append(float(loss))
            if record is not None:
                record.append({n: v.detach().clone() for n, v in module.model.state_dict().items()})
    return losses


def drift(module: DescriptorTrainer, start: torch.nn.Module, images: torch.Tensor) -> float:
    """Mean 1 - cos between the network's descriptors and the start's (eval mode)."""
    module.eval()
    with torch.no_grad():
        value = float((1 - (module.model(images) * start(images)).sum(1)).mean())
    module.train()
    return value


def student_keys() -> set[str]:
    return set(create_model("efficientnet_lite0", dim=64, pretrained=False).state_dict())


# -- anchoring ---------------------------------------------------------------------------------
def test_the_anchor_term_is_zero_before_any_update():
    """The start copy describes as the network does in its training step (BatchNorm on batch
    statistics here), so the term is 0 until the weights move."""
    module = make_module(anchor__weight=1.0)
    assert module.anchor_net is not None
    assert not any(p.requires_grad for p in module.anchor_net.parameters())
    trained = {id(p) for g in module.configure_optimizers().param_groups for p in g["params"]}
    assert trained and not trained & {id(p) for p in module.anchor_net.parameters()}
    images = photos()
    torch.manual_seed(0)
    data = module.unordered_inputs(batch_of(images, 0))
    assert float(data["anchor"].detach()) == pytest.approx(0.0, abs=1e-6)
    data["anchor"].backward()  # a gradient path, even where it is 0
    module.zero_grad()
    steps(module, images, 2)
    torch.manual_seed(0)
    assert float(module.unordered_inputs(batch_of(images, 0))["anchor"]) > 1e-4  # moved: the term sees it


def moved(module: DescriptorTrainer) -> DescriptorTrainer:
    """The network's head moved away from the start copy (which stays as it was)."""
    with torch.no_grad():
        for p in module.model.head.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(3)))
    return module


def described_stacks(module: DescriptorTrainer) -> list[torch.Tensor]:
    """Every input the network describes from now on (a forward pre-hook)."""
    stacks = []
    module.model.register_forward_pre_hook(lambda net, args: stacks.append(args[0].detach().clone()))
    return stacks


@pytest.mark.parametrize("loss, views", [("identical", 2), ("cycle", 3)])
def test_the_anchor_covers_what_the_loss_describes(loss, views):
    """Identical view describes [A, A^] (never B), the cycle [A, A^, B]: the anchor term is the mean
    1 - cos over exactly that stack, against the start copy's descriptors of it."""
    module = moved(make_module(loss__name=loss, anchor__weight=1.0))
    stacks = described_stacks(module)
    torch.manual_seed(0)
    data = module.unordered_inputs(batch_of(photos(), 0))
    assert (data["desc_b"] is None) == (loss == "identical")
    stack = stacks[0]  # the network's forward, then the start copy's (through the network's modules)
    assert len(stacks) == 2 and torch.equal(stacks[1], stack)
    assert stack.shape[0] == views * 2  # batches of 2
    with torch.no_grad():
        expected = anchor_distance(module.model(stack), mirrored_forward(module.model, module.anchor_net, stack))
    assert float(expected) > 1e-3  # the moved network describes unlike the start
    assert float(data["anchor"].detach()) == pytest.approx(float(expected), rel=1e-5)


def test_the_anchor_keeps_the_descriptors_nearer_the_start():
    images = photos()
    drifts = {}
    for mu in (0.0, 20.0):
        module = make_module(anchor__weight=mu, model__freeze_batchnorm=True)
        start = frozen_copy(module.model)
        steps(module, images, 3)
        drifts[mu] = drift(module, start, images)
    assert drifts[20.0] < 0.6 * drifts[0.0], drifts


# -- mean teacher ------------------------------------------------------------------------------
def test_the_teacher_is_the_moving_average_of_the_network():
    decay = 0.5  # large moves: a wrong update rule shows at once
    module = make_module(teacher__ema=decay)
    expected = {n: v.detach().clone() for n, v in module.model.state_dict().items()}
    after = []
    steps(module, photos(), 3, record=after)
    for student in after:
        for name, value in student.items():
            expected[name] = decay * expected[name] + (1 - decay) * value if value.is_floating_point() else value
    teacher = module.teacher_net.state_dict()
    for name, value in expected.items():
        assert torch.allclose(teacher[name], value, rtol=1e-5, atol=1e-6), name
    moved = [n for n, v in after[-1].items() if v.is_floating_point() and not torch.equal(v, after[0][n])]
    assert moved  # the network trained, so the check above is not trivial


def test_a_teacher_of_decay_one_stays_at_the_start_and_the_cycle_still_trains_the_network():
    images = photos()
    plain, taught = make_module(), make_module(teacher__ema=1.0)
    start = {n: v.clone() for n, v in taught.teacher_net.state_dict().items()}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        first_plain = plain.training_step(batch_of(images, 0), 0)
        first_taught = taught.training_step(batch_of(images, 0), 0)
    # the teacher starts as the network and describes B as the network does: the same first loss
    assert float(first_taught) == pytest.approx(float(first_plain), rel=1e-5)
    first_taught.backward()
    grads = [p.grad for p in taught.model.parameters() if p.requires_grad]
    assert all(g is not None for g in grads) and sum(float(g.abs().sum()) for g in grads) > 0
    assert all(p.grad is None for p in taught.teacher_net.parameters())
    taught.zero_grad()
    steps(taught, images, 3)
    for name, value in taught.teacher_net.state_dict().items():
        if value.is_floating_point():
            assert torch.equal(value, start[name]), name
    assert any(not torch.equal(v, start[n]) for n, v in taught.model.state_dict().items() if v.is_floating_point())


def test_ema_update_and_mirrored_forward_on_a_small_network():
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 1), torch.nn.BatchNorm2d(4)).train()
    teacher = frozen_copy(net)
    x = torch.rand(2, 3, 5, 5)
    before = {n: b.clone() for n, b in teacher.named_buffers()}
    assert torch.equal(mirrored_forward(net, teacher, x), net(x))  # net in training mode: batch statistics
    assert all(torch.equal(b, before[n]) for n, b in teacher.named_buffers())  # the copy's statistics stay
    with torch.no_grad():
        net[0].weight.add_(1.0)
    old = teacher[0].weight.clone()
    ema_update(teacher, net, 0.75)
    assert torch.allclose(teacher[0].weight, 0.75 * old + 0.25 * net[0].weight)
    assert torch.equal(teacher[1].num_batches_tracked, net[1].num_batches_tracked)  # counters copied


# -- checkpoints and exported files ------------------------------------------------------------
def test_copies_are_in_checkpoints_and_never_in_exported_models(photo_set, tmp_path):
    conf = conf_for(photo_set, tmp_path, "loss.name=cycle", "trainer.max_steps=2", "anchor.weight=0.5",
                    "teacher.ema=0.9", "model.head_init=pca", "model.head_init_batches=1",
                    "validation.save_models=true")
    train(conf, resume=None)
    keys = student_keys()
    for name in ("model.safetensors", "last.safetensors", "validation/step=0.safetensors",
                 "validation/step=2.safetensors"):
        assert set(load_model(tmp_path / name).state_dict()) == keys, name
    ckpt = tmp_path / "checkpoints" / "last.ckpt"
    state = torch.load(ckpt, map_location="cpu", weights_only=True)["state_dict"]
    for prefix in ("model.", "anchor_net.", "teacher_net."):
        assert {k[len(prefix):] for k in state if k.startswith(prefix)} == keys, prefix
    assert set(load_network_weights(ckpt)) == keys  # --init from a checkpoint takes the network alone
    # the start copy is the start after the PCA head (model.safetensors: the start, by the "start" rule)
    start = load_model(tmp_path / "model.safetensors").state_dict()
    assert all(torch.equal(state[f"anchor_net.{k}"], v) for k, v in start.items())
    anchors = column(read_metrics(tmp_path), "train/anchor")
    # 1 - cos of unit vectors: non-negative up to float rounding (identical networks at the start give ~1e-10)
    assert len(anchors) == 2 and all(a >= -1e-6 for a in anchors)


def test_checkpoints_from_other_options_resume_or_fail_clearly():
    plain = make_module()
    state = {f"model.{k}": v for k, v in plain.model.state_dict().items()}
    with pytest.raises(ValueError, match="holds no start network"):
        make_module(anchor__weight=1.0).on_load_checkpoint({"state_dict": dict(state)})
    checkpoint = {"state_dict": dict(state)}
    taught = make_module(teacher__ema=0.9)
    taught.on_load_checkpoint(checkpoint)  # the teacher begins as the checkpoint's network
    taught.load_state_dict(checkpoint["state_dict"])
    extra = {"state_dict": {**state, **{f"anchor_net.{k}": v for k, v in plain.model.state_dict().items()}}}
    plain.on_load_checkpoint(extra)
    plain.load_state_dict(extra["state_dict"])  # strict: the unused copy was dropped


def test_the_anchor_serves_the_supervised_loss_too():
    module = make_module(loss__name="distributional", anchor__weight=1.0)
    images = photos()
    batch = {"image_a": images[:2], "image_b": images[2:], "points_a": torch.full((2, 8, 2), 20.0),
             "points_b": torch.full((2, 8, 2), 30.0), "valid": torch.ones(2, 8, dtype=torch.bool)}
    data = module.supervised_inputs(batch)
    assert float(data["anchor"].detach()) == pytest.approx(0.0, abs=1e-6)
    # moved away from the start: the anchor over [A, B] enters the step's loss with its weight
    moved(module)
    stack = torch.cat([batch["image_a"], batch["image_b"]])
    with torch.no_grad():
        expected = anchor_distance(module.model(stack), mirrored_forward(module.model, module.anchor_net, stack))
        plain = module.loss(module.supervised_inputs(batch)).loss
    assert float(expected) > 1e-3
    assert float(module.supervised_inputs(batch)["anchor"].detach()) == pytest.approx(float(expected), rel=1e-5)
    module.anchor_weight = 3.0
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        loss = module.training_step(batch, 0)
    assert float(loss) == pytest.approx(float(plain) + 3.0 * float(expected), rel=1e-5)

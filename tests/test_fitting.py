import pytest
import torch

from lerobot_gaussianwam.gaussian_field.config import FitOptimConfig, FitConfig
from lerobot_gaussianwam.gaussian_field.pipeline import GaussianTeacher
from lerobot_gaussianwam.teachers.sim import sim_teacher_inputs


@pytest.fixture(scope="module")
def tabletop_inputs(tabletop_views):
    return sim_teacher_inputs(tabletop_views)


def teacher(steps=50, **optim):
    return GaussianTeacher(FitConfig(optim=FitOptimConfig(steps=steps, **optim)))


def test_fitting_lowers_every_data_term_on_a_rendered_scene(tabletop_inputs):
    result = teacher(50)(**tabletop_inputs)
    history = result.history
    assert history.loss.shape == (51, 1)
    assert history.loss[-1, 0] < 0.5 * history.loss[0, 0]
    for term in ("sem", "depth", "cov"):
        assert history.terms[term][-1, 0] < history.terms[term][0, 0], term
    obs, rendered, targets = result.observation, result.rendered, result.targets
    relative = ((rendered.depth - obs.depth).abs() / obs.depth)[targets.valid]
    assert relative.median() < 0.02
    cosine = torch.nn.functional.cosine_similarity(rendered.features, obs.features, dim=-1)[targets.valid]
    assert cosine.mean() > 0.95


def test_targets_are_only_valid_on_geometry_and_never_nan(tabletop_inputs):
    inputs = dict(tabletop_inputs)
    depth = inputs["depth"].clone()
    depth[:, 0, :40] = float("nan")  # top of view 0: no geometry
    depth[:, 0, 40:50] = 0.0  # a depth sensor's "no return"; negative depth is refused
    depth[:, 0, 50:56] = float("inf")
    inputs["depth"] = depth
    result = teacher(5)(**inputs)
    targets = result.targets
    assert not (targets.valid & ~result.observation.geo_valid).any()
    assert not targets.valid[0, 0, :7].any()  # rows 0..6 of 14 lie in pixel rows 0..55
    for name in ("semantic", "depth", "alpha"):
        assert torch.isfinite(getattr(targets, name)).all(), name
    assert (targets.depth[~targets.valid] == 0).all() and (targets.semantic[~targets.valid] == 0).all()
    assert ((targets.alpha > 1e-4) | ~targets.valid).all()


def test_a_view_without_geometry_gives_an_empty_mask_not_nan(tabletop_inputs):
    inputs = dict(tabletop_inputs)
    inputs["depth"] = inputs["depth"].clone()
    inputs["depth"][:, 1] = float("nan")
    result = teacher(5)(**inputs)
    assert not result.targets.valid[0, 1].any()
    assert result.targets.valid[0, 0].any()
    assert all(torch.isfinite(t).all() for t in (result.history.loss, result.targets.semantic, result.targets.depth))
    # A sample with no geometry at all fits to nothing, still finite.
    inputs["depth"][:] = float("nan")
    empty = teacher(3)(**inputs)
    assert not empty.targets.valid.any() and torch.isfinite(empty.history.loss).all()


def test_fitting_is_deterministic_and_batch_independent(tabletop_inputs):
    first = teacher(10)(**tabletop_inputs)
    again = teacher(10)(**tabletop_inputs)
    assert torch.equal(first.field.means, again.field.means)
    assert torch.equal(first.targets.semantic, again.targets.semantic)
    # The same sample beside a different one fits to the same field.
    other = {k: v.clone() for k, v in tabletop_inputs.items()}
    other["depth"] = other["depth"] * 1.1
    batch = {k: torch.cat([tabletop_inputs[k], other[k]]) for k in tabletop_inputs}
    both = teacher(10)(**batch)
    # Equal up to float rounding (batched matmuls round differently for other
    # shapes), which Adam's normalised steps can grow on Gaussians whose gradient is ~0.
    alone, batched = first.targets, both.targets
    assert torch.equal(batched.valid[:1], alone.valid)
    torch.testing.assert_close(batched.depth[:1], alone.depth, atol=1e-3, rtol=0)
    torch.testing.assert_close(batched.alpha[:1], alone.alpha, atol=1e-3, rtol=0)
    cosine = torch.nn.functional.cosine_similarity(batched.semantic[:1], alone.semantic, dim=-1)[alone.valid]
    assert cosine.min() > 0.9999
    torch.testing.assert_close(both.history.loss[:, :1], first.history.loss, atol=1e-4, rtol=1e-3)
    assert not torch.allclose(both.targets.depth[1:], first.targets.depth, atol=1e-2)


def test_features_move_only_when_optimised(tabletop_inputs):
    fixed = teacher(5)(**tabletop_inputs)
    assert torch.equal(fixed.field.features, fixed.observation.features.flatten(1, 3))
    assert "feature" not in fixed.history.terms
    refined = teacher(5, optimize_features=True)(**tabletop_inputs)
    assert not torch.equal(refined.field.features, refined.observation.features.flatten(1, 3))
    assert refined.history.terms["feature"][-1, 0] > 0


def test_zero_steps_renders_the_initial_field(tabletop_inputs):
    result = teacher(0)(**tabletop_inputs)
    assert result.history.loss.shape == (1, 1)
    assert result.targets.valid.any()


def test_bad_inputs_are_refused_with_one_clear_error(tabletop_inputs):
    gt = teacher(1)
    bad = dict(tabletop_inputs, features=tabletop_inputs["features"][:, :, :32])
    with pytest.raises(ValueError, match="32 channels, the teacher expects feature_dim=64"):
        gt(**bad)
    nan_features = tabletop_inputs["features"].clone()
    nan_features[0, 0, 0, 0, 0] = float("nan")
    with pytest.raises(ValueError, match="semantic features contain NaN"):
        gt(**dict(tabletop_inputs, features=nan_features))
    with pytest.raises(ValueError, match="cameras .* do not match depth"):
        gt(**dict(tabletop_inputs, intrinsics=tabletop_inputs["intrinsics"][:, :1]))


def test_compiled_teacher_gives_the_eager_results(tabletop_inputs):
    eager = teacher(3)(**tabletop_inputs)
    config = FitConfig(optim=FitOptimConfig(steps=3), compile=True)
    compiled = GaussianTeacher(config)(**tabletop_inputs)
    assert torch.equal(compiled.targets.valid, eager.targets.valid)
    # Inductor's fused kernels sum in another order, by how much depends on the CPU's vector width,
    # and three Adam steps carry the rounding: depths of ~2 m agree to ~5e-4 on an AVX-512 machine.
    for name in ("semantic", "depth", "alpha"):
        torch.testing.assert_close(getattr(compiled.targets, name), getattr(eager.targets, name), atol=1e-4, rtol=1e-3)
    torch.testing.assert_close(compiled.history.loss, eager.history.loss, atol=1e-5, rtol=1e-4)


def test_fit_cosine_equals_torch_cosine_similarity_in_values_and_gradients():
    from lerobot_gaussianwam.gaussian_field.fitting import _CosineSimilarity

    generator = torch.Generator().manual_seed(0)
    x = torch.randn(2, 3, 4, 8, generator=generator, dtype=torch.float64)
    target = torch.randn(2, 3, 4, 8, generator=generator, dtype=torch.float64)
    x[0, 0, 0] = 0.0  # an uncovered cell renders the zero vector
    target[1, 0, 0] = 1e-12  # and a near-zero target, where eps clamps
    ours, theirs = x.clone().requires_grad_(), x.clone().requires_grad_()
    cosine = _CosineSimilarity.apply(ours, target, 1e-8)
    reference = torch.nn.functional.cosine_similarity(theirs, target, dim=-1, eps=1e-8)
    torch.testing.assert_close(cosine, reference, atol=1e-12, rtol=0)
    weights = torch.randn(cosine.shape, generator=generator, dtype=torch.float64)
    (grad,) = torch.autograd.grad((cosine * weights).sum(), ours)
    (reference_grad,) = torch.autograd.grad((reference * weights).sum(), theirs)
    torch.testing.assert_close(grad, reference_grad, atol=1e-12, rtol=1e-12)  # ~1e8 at the zero vector

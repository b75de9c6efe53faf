"""Training under mixed precision, as lerobot-train drives it (accelerate's bf16 autocast): the
base computes in bf16, the distillation heads and L_G in float32."""

import pytest
import torch

from lerobot_gaussianwam.config_errors import ConfigError
from lerobot_gaussianwam.distillation.losses import DistillationWeights, GaussianDistillationHeads, distillation_losses
from lerobot_gaussianwam.policies.cosmos_policy.configuration_cosmos_policy import default_training_dtype
from lerobot_gaussianwam.policies.gaussianwam_cosmos.configuration_gaussianwam_cosmos import GaussianWamCosmosConfig
from lerobot_gaussianwam.policies.gaussianwam_cosmos.modeling_gaussianwam_cosmos import GaussianWamCosmosPolicy
from lerobot_gaussianwam.policies.gaussianwam_fastwam.modeling_gaussianwam_fastwam import GaussianWamFastWamPolicy

BF16 = {"device_type": "cpu", "dtype": torch.bfloat16}
TERMS = ("loss_sem", "loss_depth", "loss_alpha")


def test_the_heads_and_the_losses_compute_in_float32_inside_a_bf16_autocast():
    torch.manual_seed(0)
    heads = GaussianDistillationHeads(token_dim=32, feature_dim=8, hidden_dim=16)
    tokens = torch.randn(2, 1, 3, 4, 32).bfloat16()  # what a bf16 layer hands the heads
    targets = {
        "semantic": torch.randn(2, 1, 3, 4, 8),
        "depth": torch.rand(2, 1, 3, 4) + 0.5,
        "alpha": torch.rand(2, 1, 3, 4),
        "valid": torch.rand(2, 1, 3, 4) < 0.7,
    }
    weights = DistillationWeights(0.01, 0.01, 0.005, True, True, True)
    expected = heads(tokens.float())
    expected_loss, expected_terms = distillation_losses(expected, targets, weights)
    with torch.autocast(**BF16):
        predictions = heads(tokens)
        loss, terms = distillation_losses(predictions, targets, weights)
    for name, value in predictions.items():
        assert value.dtype == torch.float32, name
        assert torch.equal(value, expected[name]), name
    assert loss.dtype == torch.float32 and torch.equal(loss, expected_loss)
    assert all(torch.equal(terms[name], expected_terms[name]) for name in TERMS)


def cosmos_policy_and_batch():
    from test_gaussianwam_cosmos import batch_with_targets, tiny_config

    torch.manual_seed(0)
    return GaussianWamCosmosPolicy(tiny_config()).train(), batch_with_targets()


def fastwam_policy_and_batch():
    from test_gaussianwam_fastwam import tiny_config, training_batch

    torch.manual_seed(0)
    return GaussianWamFastWamPolicy(tiny_config()).train(), training_batch()


@pytest.mark.parametrize("make", [fastwam_policy_and_batch, cosmos_policy_and_batch], ids=["fastwam", "cosmos"])
def test_under_bf16_autocast_the_base_computes_in_bf16_and_l_g_in_float32_with_the_float32_values(make):
    policy, batch = make()
    layer = policy.distill_layer_module(policy.config.distill_layer_index)
    first_linear = next(m for m in layer.modules() if isinstance(m, torch.nn.Linear))
    computed_in = []
    first_linear.register_forward_hook(lambda _module, _inputs, output: computed_in.append(output.dtype))
    torch.manual_seed(1)
    loss32, metrics32 = policy.forward(batch)
    torch.manual_seed(1)
    with torch.autocast(**BF16):
        loss16, metrics16 = policy.forward(batch)
    assert computed_in == [torch.float32, torch.bfloat16]  # the distilled layer ran in bf16 under autocast
    assert loss16.dtype == torch.float32
    for name in TERMS:  # the same draws: L_G's terms differ by the bf16 rounding of the tokens only
        assert metrics16[name] == pytest.approx(metrics32[name], rel=0.02), name
    policy.zero_grad()
    loss16.backward()
    head_grads = [p.grad for p in policy.distill_heads.parameters()]
    assert all(g is not None and g.dtype == torch.float32 and torch.isfinite(g).all() for g in head_grads)
    assert sum(float(g.abs().sum()) for g in head_grads) > 0
    assert float(first_linear.weight.grad.abs().sum()) > 0  # L_G and the base's loss reach the layer


def test_cosmos_trains_in_bf16_on_cuda_and_float32_elsewhere_unless_told():
    assert default_training_dtype("cuda") == "bfloat16" and default_training_dtype("cuda:1") == "bfloat16"
    assert default_training_dtype("cpu") == "float32" and default_training_dtype("mps") == "float32"
    config = GaussianWamCosmosConfig(preset="tiny", device="cpu")
    assert config.dtype == "float32" and config.plain_config().dtype == "float32"
    assert GaussianWamCosmosConfig(preset="tiny", device="cpu", dtype="bfloat16").plain_config().dtype == "bfloat16"
    with pytest.raises(
        ConfigError, match=r"^unknown dtype 'bf16'; expected one of \['bfloat16', 'float16', 'float32'\]$"
    ):
        GaussianWamCosmosConfig(preset="tiny", device="cpu", dtype="bf16")

"""ResNet: torchvision parameter layout and analytic MACs against torch's flop counter."""

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from avln.models.resnet import RESNETS, ResNet, ResNetConfig, config_from_state_dict, load_torchvision_state_dict, resnet


def _meta(name: str, classes: int = 1000) -> ResNet:
    with torch.device("meta"):
        return resnet(name, classes)


# Parameter counts and state-dict sizes of torchvision's ImageNet models (torchvision.models.resnetXX()).
TORCHVISION = {"resnet18": (11_689_512, 122), "resnet34": (21_797_672, 218), "resnet50": (25_557_032, 320),
               "resnet101": (44_549_160, 626), "resnet152": (60_192_808, 932)}


@pytest.mark.parametrize("name", sorted(TORCHVISION))
def test_torchvision_parameter_counts(name):
    m = _meta(name)
    params, keys = TORCHVISION[name]
    assert sum(p.numel() for p in m.parameters()) == params
    assert len(m.state_dict()) == keys


def test_torchvision_key_names_and_shapes():
    sd = _meta("resnet50").state_dict()
    expected = {
        "conv1.weight": (64, 3, 7, 7), "bn1.running_var": (64,), "bn1.num_batches_tracked": (),
        "layer1.0.conv1.weight": (64, 64, 1, 1), "layer1.0.conv2.weight": (64, 64, 3, 3),
        "layer1.0.conv3.weight": (256, 64, 1, 1), "layer1.0.bn3.bias": (256,),
        "layer1.0.downsample.0.weight": (256, 64, 1, 1), "layer1.0.downsample.1.running_mean": (256,),
        "layer2.0.conv2.weight": (128, 128, 3, 3), "layer2.0.downsample.0.weight": (512, 256, 1, 1),
        "layer3.5.conv3.weight": (1024, 256, 1, 1), "layer4.2.bn3.weight": (2048,),
        "fc.weight": (1000, 2048), "fc.bias": (1000,),
    }
    for k, shape in expected.items():
        assert tuple(sd[k].shape) == shape, k
    assert "layer1.1.downsample.0.weight" not in sd and "layer4.3.conv1.weight" not in sd
    sd18 = _meta("resnet18").state_dict()
    assert tuple(sd18["layer2.0.downsample.0.weight"].shape) == (128, 64, 1, 1)
    assert "layer1.0.downsample.0.weight" not in sd18 and "layer1.0.conv3.weight" not in sd18
    assert tuple(sd18["fc.weight"].shape) == (1000, 512)


def test_stride_on_the_3x3_conv_v1_5():
    m = _meta("resnet50")
    assert m.layer2[0].conv1.stride == (1, 1) and m.layer2[0].conv2.stride == (2, 2)


def test_state_dict_roundtrip_from_torchvision_style_dict():
    torch.manual_seed(0)
    src = resnet("resnet18-narrow", num_classes=7).eval()
    state = {k: v.clone() for k, v in src.state_dict().items()}
    assert config_from_state_dict(state) == ResNetConfig("basic", (2, 2, 2, 2), 16, 7)
    dst = load_torchvision_state_dict(state).eval()
    x = torch.randn(2, 3, 48, 64)
    assert torch.equal(src(x), dst(x))
    with pytest.raises(RuntimeError):
        resnet("resnet18-narrow").load_state_dict({"conv1.weight": state["conv1.weight"]})


@pytest.mark.parametrize("name,hw", [("resnet18-narrow", (48, 64)), ("resnet10-narrow", (61, 77)),
                                      ("resnet50", (64, 80)), ("resnet152", (32, 48))])
def test_analytic_macs_match_flop_counter(name, hw):
    torch.manual_seed(0)
    m = resnet(name, num_classes=10).eval()
    with FlopCounterMode(display=False) as counter, torch.no_grad():
        m(torch.randn(1, 3, *hw))
    assert counter.get_total_flops() == 2 * m.macs(*hw)


def test_macs_at_imagenet_and_paper_resolution():
    # torchvision's model cards: 1.81 / 4.09 / 11.51 GFLOPS (conv + linear MACs) at 224x224
    for name, g in (("resnet18", 1.81), ("resnet50", 4.09), ("resnet152", 11.51)):
        assert _meta(name).macs(224, 224) / 1e9 == pytest.approx(g, abs=0.006)
    count = _meta("resnet152", 0).mac_count(480, 640)
    assert count.macs / 1e9 == pytest.approx(70.48, abs=0.01)
    assert count.thop > count.macs and count.bn == 4 * (count.bn // 4)


def test_features_are_pooled_final_map():
    torch.manual_seed(0)
    m = resnet("resnet10-narrow").eval()
    x = torch.randn(3, 3, 60, 80)
    f = m.forward_features(x)
    assert f.shape == (3, m.feature_dim) == (3, 128)
    assert torch.equal(m(x), f)  # no fc: forward is the feature


def test_all_named_models_build():
    assert set(RESNETS) >= {"resnet18", "resnet50", "resnet152", "resnet10-narrow"}
    with pytest.raises(ValueError):
        resnet("resnet9000")

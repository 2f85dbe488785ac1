"""Image backbones: one camera image in, a feature map out (docs/design.md section 3.1).

torchvision ResNet-18/34/50 and Swin-T (the LAW setting) or a small CNN, the CPU default. Weights come
from ``"none"`` (random initialisation) or a local state-dict file; nothing is ever downloaded.
Dimensions: N images, C channels, h x w feature cells.
"""

from __future__ import annotations

import pickle
from pathlib import Path

import torch
import torchvision
from torch import Tensor, nn

from dynflowdrive.errors import MissingInputError, UserError

BACKBONES = ("small_cnn", "resnet18", "resnet34", "resnet50", "swin_t")

# ImageNet statistics: torchvision's pretrained weights expect inputs normalised with them.
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


class Backbone(nn.Module):
    """A feature extractor with a known channel count.

    Attributes:
        out_channels: C of the feature map.
    """

    def __init__(self, body: nn.Module, out_channels: int, channels_last_output: bool = False,
                 in_channels: int = 3) -> None:
        super().__init__()
        self.body = body
        self.in_channels = in_channels
        self.out_channels = out_channels
        self.channels_last_output = channels_last_output  # Swin returns (N, h, w, C)

    def forward(self, images: Tensor) -> Tensor:
        """Feature maps of normalised images.

        Args:
            images: (N, in_channels, H, W) float, normalised with IMAGE_MEAN / IMAGE_STD.
        Returns:
            (N, C, h, w) features.
        """
        if images.ndim != 4 or images.shape[1] != self.in_channels:
            raise ValueError(f"images must be (N, {self.in_channels}, H, W), got {tuple(images.shape)}")
        features = self.body(images)
        if self.channels_last_output:
            features = features.permute(0, 3, 1, 2)  # (N, h, w, C) -> (N, C, h, w)
        return features


def _conv(in_channels: int, out_channels: int, stride: int) -> list[nn.Module]:
    """3x3 convolution, GroupNorm (identical in train and eval mode) and ReLU."""
    return [nn.Conv2d(in_channels, out_channels, 3, stride=stride, padding=1, bias=False),
            nn.GroupNorm(8, out_channels), nn.ReLU(inplace=True)]


def small_cnn(in_channels: int = 3) -> nn.Sequential:
    """Three stride-2 convolutions and one at stride 8 (128 channels): 64 x 112 images give 8 x 14 cells.

    The refinement happens only at the coarsest level, where it is cheap: forward + backward of 48
    images of 64 x 112 take about 0.14 s on two CPU cores.
    """
    return nn.Sequential(*_conv(in_channels, 32, 2), *_conv(32, 64, 2), *_conv(64, 128, 2), *_conv(128, 128, 1))


def _resnet_body(model: torchvision.models.ResNet) -> nn.Sequential:
    """A torchvision ResNet without its pooling and classifier (stride 32)."""
    return nn.Sequential(model.conv1, model.bn1, model.relu, model.maxpool,
                         model.layer1, model.layer2, model.layer3, model.layer4)


def read_state_dict(path: str | Path) -> dict[str, Tensor]:
    """Tensors of a local weight file: safetensors, or a pickled state dict read with ``weights_only=True``.

    A pickled file may wrap its state dict under ``"state_dict"`` or ``"model"`` (common checkpoint layouts).
    """
    path = Path(path)
    if not path.is_file():
        raise MissingInputError(f"weight file {path} does not exist (weights are never downloaded)")
    if path.suffix == ".safetensors":
        from dynflowdrive.io.files import read_safetensors

        return read_safetensors(path)[0]
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:  # weights_only refuses anything but tensors and plain containers
        reason = str(error).strip().splitlines()[0]
        raise UserError(f"{path}: refused, the pickle holds more than tensors and plain data ({reason})") from None
    except (RuntimeError, EOFError) as error:
        raise UserError(f"{path}: not a readable weight file ({error}); it is truncated or corrupted") from None
    for key in ("state_dict", "model"):
        if isinstance(data, dict) and isinstance(data.get(key), dict):
            data = data[key]
    if not isinstance(data, dict):
        raise UserError(f"{path} holds a {type(data).__name__}, expected a state dict")
    return data


def _load_weights(model: nn.Module, path: str | Path, classifier_prefixes: tuple[str, ...]) -> None:
    """Load a state dict into ``model``; only the classifier (unused here) may be missing from the file."""
    state = read_state_dict(path)
    result = model.load_state_dict(state, strict=False)
    missing = [k for k in result.missing_keys if not k.startswith(classifier_prefixes)]
    if missing or result.unexpected_keys:
        raise UserError(f"{path} does not match the backbone: missing {missing[:5]}, "
                         f"unexpected {result.unexpected_keys[:5]}")


def widen_input(conv: nn.Conv2d, in_channels: int, zero_new: bool = True) -> nn.Conv2d:
    """A copy of ``conv`` taking ``in_channels`` inputs; the first ones keep their weights.

    With ``zero_new`` (for loaded, pretrained weights) the added inputs start at zero, so the widened
    network first computes what the pretrained one did; otherwise they keep a fresh random initialisation.
    """
    if in_channels == conv.in_channels:
        return conv
    wide = nn.Conv2d(in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                     conv.dilation, conv.groups, conv.bias is not None)
    with torch.no_grad():
        if zero_new:
            wide.weight.zero_()
        wide.weight[:, : conv.in_channels] = conv.weight
        if conv.bias is not None:
            wide.bias.copy_(conv.bias)
    return wide


def build_backbone(name: str, weights: str = "none", in_channels: int = 3) -> Backbone:
    """The backbone called ``name`` (one of BACKBONES) with ``weights`` "none" or a local file path.

    ``in_channels`` > 3 widens the first convolution after any weights are loaded (see :func:`widen_input`):
    the planner with ``model.history`` feeds the change since the previous frame as three more channels.
    """
    if name == "small_cnn":
        body = small_cnn()
        if weights != "none":
            _load_weights(body, weights, ())
        body[0] = widen_input(body[0], in_channels, zero_new=weights != "none")
        return Backbone(body, out_channels=128, in_channels=in_channels)
    constructors = {
        "resnet18": (torchvision.models.resnet18, 512),
        "resnet34": (torchvision.models.resnet34, 512),
        "resnet50": (torchvision.models.resnet50, 2048),
        "swin_t": (torchvision.models.swin_t, 768),
    }
    if name not in constructors:
        raise ValueError(f"unknown backbone {name!r}; valid: {', '.join(BACKBONES)}")
    constructor, channels = constructors[name]
    model = constructor(weights=None)  # weights=None: torchvision downloads nothing
    if weights != "none":
        _load_weights(model, weights, ("fc.", "head.", "norm."))
    if name == "swin_t":
        model.features[0][0] = widen_input(model.features[0][0], in_channels, zero_new=weights != "none")
        return Backbone(model.features, out_channels=channels, channels_last_output=True, in_channels=in_channels)
    model.conv1 = widen_input(model.conv1, in_channels, zero_new=weights != "none")
    return Backbone(_resnet_body(model), out_channels=channels, in_channels=in_channels)

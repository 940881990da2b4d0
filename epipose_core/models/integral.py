"""The Integral Pose network of EpipolarPose: a ResNet, three deconvolutions and a soft-argmax.

Sun et al., "Integral Human Pose Regression" (ECCV 2018), as EpipolarPose uses it: a torchvision
ResNet without its pooling and classifier, three transposed convolutions (256 filters, 4x4,
stride 2, batch norm, ReLU) that bring the features to 1/4 of the input size, and a 1x1
convolution to J x D channels, read as one (D, H/4, W/4) volume per joint. A softmax over each
volume and its expected coordinates (the soft-argmax) give the joints; the 2D pose is the x, y
of the same volume.

Coordinates come out normalised to [-0.5, 0.5): x across the input's width, y down its
height, z over the D depth bins (what z means is set by the training targets).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch
import torchvision
from torch import nn

__all__ = [
    "BACKBONES",
    "IntegralPoseNet",
    "ModelConfig",
    "expected_coordinates",
    "joint_probability",
    "normalise_image",
    "soft_argmax",
]

BACKBONES = {
    18: torchvision.models.resnet18,
    34: torchvision.models.resnet34,
    50: torchvision.models.resnet50,
}
DECONV_FILTERS = 256
_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


@dataclass(frozen=True)
class ModelConfig:
    """What builds a model; stored in every checkpoint.

    Attributes:
        backbone: ResNet depth, 18, 34 or 50.
        n_joints: J.
        depth_bins: D, the volume's depth resolution; 1 makes a 2D model.
        input_size: the square input side in pixels (256 in the paper, smaller on a CPU).
        joint_order: 'h36m' (our 17) or 'mpii' (16, the authors' 2D and self-supervised
            models).
        deconv_bias: whether the deconvolutions have a bias (the authors' have none).
    """

    backbone: int = 50
    n_joints: int = 17
    depth_bins: int = 64
    input_size: int = 256
    joint_order: str = "h36m"
    deconv_bias: bool = False

    def __post_init__(self):
        if self.backbone not in BACKBONES:
            raise ValueError(f"backbone must be one of {sorted(BACKBONES)}, got {self.backbone}")
        if self.n_joints < 1 or self.depth_bins < 1:
            raise ValueError(
                f"need n_joints, depth_bins >= 1, got {self.n_joints}, {self.depth_bins}"
            )
        if self.input_size < 32 or self.input_size % 32:
            raise ValueError(f"input_size must be a multiple of 32, got {self.input_size}")

    def to_dict(self) -> dict:
        """The fields by name, as checkpoints and exported files store them."""
        return asdict(self)


def normalise_image(image_bgr: np.ndarray) -> torch.Tensor:
    """(S, S, 3) uint8 BGR crop to the (3, S, S) float input: RGB, ImageNet mean and std (what
    torchvision's backbones expect)."""
    pixels = (image_bgr[..., ::-1].astype(np.float32) / 255.0 - _MEAN) / _STD
    return torch.from_numpy(np.ascontiguousarray(pixels.transpose(2, 0, 1)))


def joint_probability(volume: torch.Tensor, n_joints: int, depth_bins: int) -> torch.Tensor:
    """Each joint's softmax over its whole volume.

    Args:
        volume: (N, J * D, H, W) logits, channel j * D + d is joint j at depth bin d.
        n_joints: J.
        depth_bins: D.

    Returns:
        (N, J, D, H, W) probabilities, each joint's summing to 1.
    """
    n, channels, height, width = volume.shape
    if channels != n_joints * depth_bins:
        raise ValueError(
            f"volume has {channels} channels, expected {n_joints} joints x {depth_bins} bins"
        )
    probability = torch.softmax(volume.reshape(n, n_joints, -1).float(), dim=-1)
    return probability.reshape(n, n_joints, depth_bins, height, width)


def expected_coordinates(probability: torch.Tensor) -> torch.Tensor:
    """(N, J, 3) expected (x, y, z) of (N, J, D, H, W) probabilities: index / size - 0.5."""
    depth_bins, height, width = probability.shape[-3:]
    axes = [
        torch.arange(size, device=probability.device, dtype=probability.dtype)
        for size in (width, height, depth_bins)
    ]
    x = (probability.sum(dim=(2, 3)) * axes[0]).sum(-1) / width
    y = (probability.sum(dim=(2, 4)) * axes[1]).sum(-1) / height
    z = (probability.sum(dim=(3, 4)) * axes[2]).sum(-1) / depth_bins
    return torch.stack([x, y, z], dim=-1) - 0.5


def soft_argmax(volume: torch.Tensor, n_joints: int, depth_bins: int) -> torch.Tensor:
    """Expected (x, y, z) of each joint's softmax-normalised volume.

    Args:
        volume: (N, J * D, H, W) logits, channel j * D + d is joint j at depth bin d.
        n_joints: J.
        depth_bins: D.

    Returns:
        (N, J, 3) coordinates in [-0.5, 0.5): x / W, y / H and z / D, minus one half.
    """
    return expected_coordinates(joint_probability(volume, n_joints, depth_bins))


class IntegralPoseNet(nn.Module):
    """ResNet + deconvolutions + soft-argmax; ``forward`` maps (N, 3, H, W) to (N, J, 3).

    The backbone's layers sit directly on the module (``conv1``, ``bn1``, ``layer1``..``layer4``)
    and the head is ``deconv_layers`` and ``final_layer``: the names of the authors' released
    weights, so their state dicts load as they are.
    """

    kind = "image"

    def __init__(self, config: ModelConfig = ModelConfig()):
        super().__init__()
        self.config = config
        resnet = BACKBONES[config.backbone](weights=None)
        self.conv1, self.bn1, self.relu, self.maxpool = (
            resnet.conv1,
            resnet.bn1,
            resnet.relu,
            resnet.maxpool,
        )
        self.layer1, self.layer2 = resnet.layer1, resnet.layer2
        self.layer3, self.layer4 = resnet.layer3, resnet.layer4
        channels = resnet.fc.in_features
        blocks: list[nn.Module] = []
        for _ in range(3):
            blocks += [
                nn.ConvTranspose2d(
                    channels,
                    DECONV_FILTERS,
                    kernel_size=4,
                    stride=2,
                    padding=1,
                    output_padding=0,
                    bias=config.deconv_bias,
                ),
                nn.BatchNorm2d(DECONV_FILTERS),
                nn.ReLU(inplace=True),
            ]
            channels = DECONV_FILTERS
        self.deconv_layers = nn.Sequential(*blocks)
        self.final_layer = nn.Conv2d(DECONV_FILTERS, config.n_joints * config.depth_bins, 1)
        self._initialise_head()

    def _initialise_head(self) -> None:
        # Small head weights start every volume near uniform: the soft-argmax begins at the
        # centre instead of wherever a random large logit happens to be.
        for module in self.deconv_layers.modules():
            if isinstance(module, nn.ConvTranspose2d):
                nn.init.normal_(module.weight, std=0.001)
            elif isinstance(module, nn.BatchNorm2d):
                nn.init.ones_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.final_layer.weight, std=0.001)
        assert self.final_layer.bias is not None  # a Conv2d made with its default bias=True
        nn.init.zeros_(self.final_layer.bias)

    def volume(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) normalised images to (N, J * D, H / 4, W / 4) logits."""
        if images.ndim != 4 or images.shape[1] != 3:
            raise ValueError(f"images must be (N, 3, H, W), got {tuple(images.shape)}")
        x = self.maxpool(self.relu(self.bn1(self.conv1(images))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.final_layer(self.deconv_layers(x))

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        """(N, 3, H, W) to (N, J, 3) joints (z is 0 for a 2D model, depth_bins = 1)."""
        joints = soft_argmax(self.volume(images), self.config.n_joints, self.config.depth_bins)
        if self.config.depth_bins == 1:
            joints = torch.cat([joints[..., :2], torch.zeros_like(joints[..., 2:])], dim=-1)
        return joints

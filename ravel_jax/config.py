"""Model configurations: Gemma experts, the SigLIP tower, and pi0 / pi0.5 on top.

Configs are frozen dataclasses. `Pi0Config.create(rngs)` builds the model it describes. Named
presets follow openpi: Gemma variants `dummy`, `gemma_300m`, `gemma_2b`; SigLIP `So400m/14`;
RAVEL's Fast Observation Pathway takes ConvNeXt encoder variants `tiny`, `base` (`FopConfig`).
Any other size is a plain constructor call, for example
`GemmaConfig(width=512, depth=6, mlp_dim=2048, num_heads=8, num_kv_heads=2, head_dim=64)`.
"""

from __future__ import annotations

import dataclasses
from typing import Literal

PALIGEMMA_VOCAB_SIZE = 257152
IMAGE_KEYS = ("base_0_rgb", "left_wrist_0_rgb", "right_wrist_0_rgb")
IMAGE_RESOLUTION = (224, 224)


@dataclasses.dataclass(frozen=True)
class GemmaConfig:
    """One Gemma expert. `num_heads * head_dim` need not equal `width`."""

    width: int
    depth: int
    mlp_dim: int
    num_heads: int
    num_kv_heads: int
    head_dim: int

    def __post_init__(self):
        if self.num_heads % self.num_kv_heads:
            raise ValueError(
                f"num_heads={self.num_heads} is not a multiple of num_kv_heads={self.num_kv_heads}"
            )


GEMMA_VARIANTS: dict[str, GemmaConfig] = {
    "dummy": GemmaConfig(width=64, depth=4, mlp_dim=128, num_heads=8, num_kv_heads=1, head_dim=16),
    "gemma_300m": GemmaConfig(
        width=1024, depth=18, mlp_dim=4096, num_heads=8, num_kv_heads=1, head_dim=256
    ),
    "gemma_2b": GemmaConfig(
        width=2048, depth=18, mlp_dim=16384, num_heads=8, num_kv_heads=1, head_dim=256
    ),
}


@dataclasses.dataclass(frozen=True)
class SiglipConfig:
    """SigLIP ViT with a learned position embedding and no pooling (openpi's image tower)."""

    width: int = 1152
    depth: int = 27
    mlp_dim: int = 4304
    num_heads: int = 16
    patch_size: int = 14
    image_size: int = 224

    @property
    def num_patches(self) -> int:
        return (self.image_size // self.patch_size) ** 2

    @property
    def head_dim(self) -> int:
        return self.width // self.num_heads


SIGLIP_VARIANTS: dict[str, SiglipConfig] = {
    "So400m/14": SiglipConfig(),
    # The tower of the openpi fixture (shared/fixtures/openpi_pi05_dummy).
    "fixture": SiglipConfig(width=48, depth=2, mlp_dim=96, num_heads=3),
}


def gemma_variant(name_or_config: str | GemmaConfig) -> GemmaConfig:
    if isinstance(name_or_config, GemmaConfig):
        return name_or_config
    try:
        return GEMMA_VARIANTS[name_or_config]
    except KeyError:
        raise ValueError(
            f"unknown Gemma variant {name_or_config!r}; known: {sorted(GEMMA_VARIANTS)}"
        ) from None


def siglip_variant(name_or_config: str | SiglipConfig) -> SiglipConfig:
    if isinstance(name_or_config, SiglipConfig):
        return name_or_config
    try:
        return SIGLIP_VARIANTS[name_or_config]
    except KeyError:
        raise ValueError(
            f"unknown SigLIP variant {name_or_config!r}; known: {sorted(SIGLIP_VARIANTS)}"
        ) from None


# ConvNeXt stage widths and depths (Liu et al. 2022, "A ConvNet for the 2020s").
CONVNEXT_VARIANTS: dict[str, tuple[tuple[int, ...], tuple[int, ...]]] = {
    "tiny": ((96, 192, 384, 768), (3, 3, 9, 3)),
    "base": ((128, 256, 512, 1024), (3, 3, 27, 3)),
}


@dataclasses.dataclass(frozen=True)
class FopConfig:
    """RAVEL's Fast Observation Pathway: a ConvNeXt encoder and gated cross-attention adapters.

    `widths` / `depths`: the encoder's stages (default ConvNeXt-T; the paper's DOM runs use
    ConvNeXt-B, `FopConfig.from_variant("base", layers=...)`). `image_size`: the square input
    the encoder sees; camera images of another size are resized-with-pad to it. `image_keys`:
    the cameras FOP encodes, None for all of the model's. `num_heads`: heads of each adapter's
    cross-attention (the expert width must divide by it). `layers`: the action-expert layer
    indices, increasing, after which an adapter runs.
    """

    layers: tuple[int, ...]
    widths: tuple[int, ...] = CONVNEXT_VARIANTS["tiny"][0]
    depths: tuple[int, ...] = CONVNEXT_VARIANTS["tiny"][1]
    image_size: int = 224
    image_keys: tuple[str, ...] | None = None
    num_heads: int = 8

    def __post_init__(self):
        if not self.widths or len(self.widths) != len(self.depths):
            raise ValueError(
                f"FOP encoder: widths {self.widths} and depths {self.depths} must be non-empty "
                "and of one length (one entry per stage)"
            )
        if self.image_size % self.stride:
            raise ValueError(
                f"FOP image_size={self.image_size} is not a multiple of the encoder's total "
                f"stride {self.stride} (4 x 2^(stages - 1))"
            )
        if not self.layers or list(self.layers) != sorted(set(self.layers)) or self.layers[0] < 0:
            raise ValueError(
                f"FOP layers must be non-empty, non-negative and strictly increasing, got {self.layers}"
            )
        if self.image_keys is not None and not self.image_keys:
            raise ValueError("FOP image_keys is empty; pass None for all of the model's cameras")

    @classmethod
    def from_variant(cls, name: str, **kwargs) -> "FopConfig":
        try:
            widths, depths = CONVNEXT_VARIANTS[name]
        except KeyError:
            raise ValueError(
                f"unknown ConvNeXt variant {name!r}; known: {sorted(CONVNEXT_VARIANTS)}"
            ) from None
        return cls(widths=widths, depths=depths, **kwargs)

    @property
    def stride(self) -> int:
        """Input pixels per output token along each side: 4 (stem) x 2 per later stage."""
        return 4 * 2 ** (len(self.widths) - 1)

    @property
    def tokens_per_camera(self) -> int:
        return (self.image_size // self.stride) ** 2


@dataclasses.dataclass(frozen=True)
class Pi0Config:
    """pi0 (`pi05=False`) or pi0.5 (`pi05=True`), as openpi's `Pi0Config` defines them.

    `dtype` is the activation dtype (openpi's `dtype`); parameters are created in float32 and
    may be cast (openpi serves every leaf in bfloat16). `offset_conditioning` adds RAVEL's
    temporal-offset encoder (`offset_mlp_in`, `offset_mlp_out`) to the action expert; `fop`
    adds the Fast Observation Pathway (the `fop` subtree).
    """

    pi05: bool = True
    vlm: GemmaConfig = GEMMA_VARIANTS["gemma_2b"]
    expert: GemmaConfig = GEMMA_VARIANTS["gemma_300m"]
    vision: SiglipConfig = SIGLIP_VARIANTS["So400m/14"]
    vocab_size: int = PALIGEMMA_VOCAB_SIZE
    action_dim: int = 32
    action_horizon: int = 50
    max_token_len: int | None = None
    dtype: Literal["bfloat16", "float32"] = "bfloat16"
    image_keys: tuple[str, ...] = IMAGE_KEYS
    # RAVEL: condition the action expert on the temporal offset delta (zero-initialised MLP).
    offset_conditioning: bool = False
    # RAVEL: the Fast Observation Pathway into chosen action-expert layers.
    fop: FopConfig | None = None

    def __post_init__(self):
        if self.max_token_len is None:
            object.__setattr__(self, "max_token_len", 200 if self.pi05 else 48)
        for field in ("depth", "num_heads", "num_kv_heads", "head_dim"):
            if getattr(self.vlm, field) != getattr(self.expert, field):
                raise ValueError(
                    f"the VLM and the action expert must share {field}: "
                    f"{getattr(self.vlm, field)} != {getattr(self.expert, field)}"
                )
        if self.dtype not in ("bfloat16", "float32"):
            raise ValueError(f"dtype must be 'bfloat16' or 'float32', got {self.dtype!r}")
        if self.fop is not None:
            self._check_fop(self.fop)

    def _check_fop(self, fop: FopConfig) -> None:
        if fop.layers[-1] >= self.expert.depth:
            raise ValueError(
                f"FOP layers {fop.layers}: the action expert has layers 0..{self.expert.depth - 1}"
            )
        unknown = [key for key in self.fop_image_keys if key not in self.image_keys]
        if unknown:
            raise ValueError(f"FOP cameras {unknown} are not among the model's image_keys {self.image_keys}")
        if self.expert.width % fop.num_heads:
            raise ValueError(
                f"FOP num_heads={fop.num_heads} does not divide the expert width {self.expert.width}"
            )

    @classmethod
    def from_variants(
        cls,
        paligemma_variant: str = "gemma_2b",
        action_expert_variant: str = "gemma_300m",
        vision_variant: str = "So400m/14",
        **kwargs,
    ) -> "Pi0Config":
        return cls(
            vlm=gemma_variant(paligemma_variant),
            expert=gemma_variant(action_expert_variant),
            vision=siglip_variant(vision_variant),
            **kwargs,
        )

    @property
    def kind(self) -> str:
        return "pi05" if self.pi05 else "pi0"

    @property
    def prefix_len(self) -> int:
        return len(self.image_keys) * self.vision.num_patches + self.max_token_len

    @property
    def fop_image_keys(self) -> tuple[str, ...]:
        """The cameras FOP encodes (all of `image_keys` unless `fop.image_keys` names some)."""
        if self.fop is None:
            return ()
        return self.image_keys if self.fop.image_keys is None else self.fop.image_keys

    @property
    def suffix_len(self) -> int:
        return self.action_horizon + (0 if self.pi05 else 1)

    def replace(self, **changes) -> "Pi0Config":
        return dataclasses.replace(self, **changes)

    def create(self, rngs):
        """Builds the `Pi0` model this config describes (float32 parameters)."""
        from ravel_jax.models.pi0 import Pi0

        return Pi0(self, rngs=rngs)


def fixture_config(**changes) -> Pi0Config:
    """The configuration of shared/fixtures/openpi_pi05_dummy (and of the bundled checkpoint)."""
    base = Pi0Config.from_variants(
        "dummy",
        "dummy",
        "fixture",
        pi05=True,
        vocab_size=1024,
        action_dim=32,
        action_horizon=10,
        max_token_len=48,
    )
    return base.replace(**changes)

"""The key map between openpi's JAX parameter tree and PyTorch state dicts, both directions.

JAX side: openpi's pure dict, '/'-joined paths, layers stacked on a leading depth axis L
(`PaliGemma/llm/layers/attn/q_einsum/w` [L, N, D, H]). PyTorch side: the names of openpi's
`PI0Pytorch` (`examples/convert_jax_model_to_pytorch.py`), which LeRobot's `PI05Pytorch` shares;
LeRobot's `PI05Policy` puts the same names under `model.` (`prefix=LEROBOT_PREFIX`). Torch
weights are [out, in]. Axis letters: L layers, N query heads, K kv heads, H head dim, D width,
F mlp dim, V vocab; SigLIP W width, n heads, h head dim, P patch, C channels, T patches.

Per layer l (JAX slice [l]), `Gemma` = `paligemma_with_expert.paligemma.model.language_model`
for the VLM (unsuffixed JAX names) and `paligemma_with_expert.gemma_expert.model` for the action
expert (JAX names ending in `_1`):

    attn/q_einsum/w [N, D, H]        Gemma.layers.l.self_attn.q_proj.weight [N*H, D]
    attn/kv_einsum/w [2, K, D, H]    k_proj, v_proj .weight [K*H, D] each
    attn/qkv_einsum/w [3, N, D, H]   q_proj, k_proj, v_proj (openpi's layout when K == N)
    attn/attn_vec_einsum/w [N, H, D] o_proj.weight [D, N*H]
    mlp/gating_einsum [2, D, F]      mlp.gate_proj, mlp.up_proj .weight [F, D]
    mlp/linear [F, D]                mlp.down_proj.weight [D, F]
    pre_attention_norm/scale [D]     input_layernorm.weight (both sides use 1 + w)
    pre_ffw_norm/scale [D]           post_attention_layernorm.weight
    <norm>/Dense_0/{kernel,bias}     <torch norm>.dense.{weight [3D, C], bias} (pi0.5 adaRMS)
    final_norm/...                   Gemma.norm.{weight | dense.*} (no layer index)
    embedder/input_embedding [V, D]  ...language_model.embed_tokens.weight

The o_proj rule is the general one (heads x head_dim need not equal the width); openpi's script
uses a form that is right only when N*H == D. SigLIP under
`paligemma_with_expert.paligemma.model.vision_tower.vision_model` (layer axis on the encoder
block): patch kernel [P, P, C, W] -> [W, C, P, P]; pos_embedding [1, T, W] -> [T, W]; attention
query/key/value kernels [W, n, h] -> [n*h, W], their biases [n, h] -> [n*h], out [n, h, W] ->
[W, n*h]; LayerNorm_0/1 -> layer_norm1/2; MlpBlock_0 Dense_0/1 -> mlp.fc1/fc2; encoder_norm ->
post_layernorm; `img/head` -> `multi_modal_projector.linear`. The action heads keep their names
(`action_in_proj/kernel` -> `action_in_proj.weight`, transposed). All maps move data only, so a
round trip is bitwise exact in every dtype.

Export also writes `paligemma.lm_head.weight` (a copy of the embedding) and a zero
`gemma_expert.lm_head.weight` [V, D_expert]: both models carry these unused tensors and load
with `strict=True` only when they are present. Import reads `embed_tokens`, falls back to
`paligemma.lm_head` when only that is present (openpi's converter drops the tied name), and
ignores both lm_heads.

RAVEL's additions (`EXTENSION_NAMES`: the offset encoder `offset_mlp_in`, `offset_mlp_out` and
the `fop` subtree) travel under `ravel.` by the generic rule: path components joined by '.', a
final 2-D `kernel` becomes `weight` transposed, any other leaf keeps its name and layout
(`offset_mlp_in/kernel` [I, O] <-> `ravel.offset_mlp_in.weight` [O, I]). Any other unknown key is
an error unless `keep_extra`; kept ones map by the same rule without the `ravel.` prefix. The
generic rule refuses names it could not invert: a 2-D JAX leaf named `weight`, a 2-D torch
tensor named `kernel`, or a JAX path component containing '.'.
"""

from __future__ import annotations

import dataclasses
import json
import math
import pathlib
import shutil
from collections.abc import Callable, Iterator, Mapping

import numpy as np
from tqdm import tqdm

from ravel_jax.config import (
    GEMMA_VARIANTS,
    SIGLIP_VARIANTS,
    GemmaConfig,
    Pi0Config,
    SiglipConfig,
)
from ravel_jax.checkpoints import openpi
from ravel_jax.checkpoints.safetensors_io import SafetensorsReader, SafetensorsWriter
from ravel_jax.checkpoints.training_record import (
    TrainingRecord,
    read_training_record,
    reconcile,
    training_record_path,
    write_training_record,
)
from ravel_jax.errors import CheckpointError, CheckpointMismatchError

LEROBOT_PREFIX = "model."
EXTENSION_PREFIX = "ravel."
EXTENSION_NAMES = ("offset_mlp_in", "offset_mlp_out", "fop")

_PALIGEMMA = "paligemma_with_expert.paligemma"
_VLM = f"{_PALIGEMMA}.model.language_model"
_EXPERT = "paligemma_with_expert.gemma_expert.model"
_VISION = f"{_PALIGEMMA}.model.vision_tower.vision_model"
EMBED_TOKENS = f"{_VLM}.embed_tokens.weight"
PALIGEMMA_LM_HEAD = f"{_PALIGEMMA}.lm_head.weight"
EXPERT_LM_HEAD = "paligemma_with_expert.gemma_expert.lm_head.weight"
_EMBEDDING = "PaliGemma/llm/embedder/input_embedding"
_EXPERT_MLP_OUT = "PaliGemma/llm/layers/mlp_1/linear"

Shape = tuple[int, ...]
Metadata = Mapping[str, tuple[Shape, np.dtype]]


# ----------------------------------------------------------------------------------------------
# Tensor transforms: one JAX piece (a leaf, or its slice for one layer and one part) <-> one
# torch tensor. `torch_shape(jax_shape)` and `jax_shape(torch_shape, split)` give the shapes;
# `split(rows)` -> (heads, head_dim) undoes a flattened head axis.
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Transform:
    rank: int | None  # rank of the JAX piece (None: any)
    torch_rank: int | None  # rank of the torch tensor (None: any)
    to_torch: Callable[[np.ndarray], np.ndarray]
    to_jax: Callable[[np.ndarray, Shape], np.ndarray]
    torch_shape: Callable[[Shape], Shape]
    jax_shape: Callable[[Shape, Callable[[int], tuple[int, int]]], Shape]


def _heads_in_jax_shape(t: Shape, split) -> Shape:  # [n*h, D] -> [n, D, h]
    n, h = split(t[0])
    return (n, t[1], h)


def _heads_out_jax_shape(t: Shape, split) -> Shape:  # [D, n*h] -> [n, h, D]
    n, h = split(t[1])
    return (n, h, t[0])


def _dense_heads_jax_shape(t: Shape, split) -> Shape:  # [n*h, W] -> [W, n, h]
    return (t[1], *split(t[0]))


_TRANSFORMS: dict[str, _Transform] = {
    "same": _Transform(None, None, lambda j: j, lambda t, s: t, lambda s: s, lambda t, split: t),
    "linear": _Transform(
        2, 2, lambda j: j.T, lambda t, s: t.T, lambda s: s[::-1], lambda t, split: t[::-1]
    ),
    # q/k/v einsum [n, D, h] <-> [n*h, D]
    "heads_in": _Transform(
        3,
        2,
        lambda j: j.transpose(0, 2, 1).reshape(j.shape[0] * j.shape[2], j.shape[1]),
        lambda t, s: t.reshape(s[0], s[2], s[1]).transpose(0, 2, 1),
        lambda s: (s[0] * s[2], s[1]),
        _heads_in_jax_shape,
    ),
    # attention output [n, h, D] <-> [D, n*h]
    "heads_out": _Transform(
        3,
        2,
        lambda j: j.reshape(j.shape[0] * j.shape[1], j.shape[2]).T,
        lambda t, s: t.T.reshape(s),
        lambda s: (s[2], s[0] * s[1]),
        _heads_out_jax_shape,
    ),
    # SigLIP q/k/v Dense kernel [W, n, h] <-> [n*h, W]
    "dense_heads": _Transform(
        3,
        2,
        lambda j: j.reshape(j.shape[0], j.shape[1] * j.shape[2]).T,
        lambda t, s: t.T.reshape(s),
        lambda s: (s[1] * s[2], s[0]),
        _dense_heads_jax_shape,
    ),
    # SigLIP q/k/v bias [n, h] <-> [n*h]
    "flat_heads": _Transform(
        2,
        1,
        lambda j: j.reshape(-1),
        lambda t, s: t.reshape(s),
        lambda s: (s[0] * s[1],),
        lambda t, split: split(t[0]),
    ),
    # patch conv HWIO [P, P, C, W] <-> OIHW [W, C, P, P]
    "conv": _Transform(
        4,
        4,
        lambda j: j.transpose(3, 2, 0, 1),
        lambda t, s: t.transpose(2, 3, 1, 0),
        lambda s: (s[3], s[2], s[0], s[1]),
        lambda t, split: (t[2], t[3], t[1], t[0]),
    ),
    # learned position embedding [1, T, W] <-> [T, W]
    "squeeze": _Transform(
        3,
        2,
        lambda j: j.reshape(j.shape[1:]),
        lambda t, s: t.reshape(s),
        lambda s: s[1:],
        lambda t, split: (1, *t),
    ),
}


# ----------------------------------------------------------------------------------------------
# The rule table
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class _Rule:
    """One JAX leaf and its torch names (templates with `{layer}` when stacked).

    Several names mean the leaf's first axis after the layer axis indexes them (kv_einsum: k, v).
    `heads` names the head split the inverse needs ("gemma": rows of head_dim, "vision": rows
    over the SigLIP head count). `when` lists the model flags under which the leaf must exist:
    "pi05" / "pi0" and "fused" / "unfused" (qkv_einsum when K == N, else q_einsum + kv_einsum).
    """

    jax_path: str
    torch_names: tuple[str, ...]
    kind: str
    heads: str | None = None
    when: tuple[str, ...] = ()

    @property
    def stacked(self) -> bool:
        return "{layer}" in self.torch_names[0]


def _gemma_rules(suffix: str, module: str) -> list[_Rule]:
    layers, layer = "PaliGemma/llm/layers", f"{module}.layers.{{layer}}"
    attn = f"{layer}.self_attn"
    q, k, v = (f"{attn}.{name}_proj.weight" for name in "qkv")
    # The VLM's norms are plain RMSNorm; the expert's are adaRMS (Dense_0) in pi0.5.
    plain = ("pi0",) if suffix else ()
    rules = [
        _Rule(f"{layers}/attn/q_einsum{suffix}/w", (q,), "heads_in", "gemma", ("unfused",)),
        _Rule(f"{layers}/attn/kv_einsum{suffix}/w", (k, v), "heads_in", "gemma", ("unfused",)),
        _Rule(f"{layers}/attn/qkv_einsum{suffix}/w", (q, k, v), "heads_in", "gemma", ("fused",)),
        _Rule(f"{layers}/attn/attn_vec_einsum{suffix}/w", (f"{attn}.o_proj.weight",), "heads_out", "gemma"),
        _Rule(
            f"{layers}/mlp{suffix}/gating_einsum",
            (f"{layer}.mlp.gate_proj.weight", f"{layer}.mlp.up_proj.weight"),
            "linear",
        ),
        _Rule(f"{layers}/mlp{suffix}/linear", (f"{layer}.mlp.down_proj.weight",), "linear"),
    ]
    norms = [
        (f"{layers}/pre_attention_norm{suffix}", f"{layer}.input_layernorm"),
        (f"{layers}/pre_ffw_norm{suffix}", f"{layer}.post_attention_layernorm"),
        (f"PaliGemma/llm/final_norm{suffix}", f"{module}.norm"),
    ]
    for jax_norm, torch_norm in norms:
        rules.append(_Rule(f"{jax_norm}/scale", (f"{torch_norm}.weight",), "same", when=plain))
        if suffix:
            rules += [
                _Rule(f"{jax_norm}/Dense_0/kernel", (f"{torch_norm}.dense.weight",), "linear", when=("pi05",)),
                _Rule(f"{jax_norm}/Dense_0/bias", (f"{torch_norm}.dense.bias",), "same", when=("pi05",)),
            ]
    return rules


def _vision_rules() -> list[_Rule]:
    block, layer = "PaliGemma/img/Transformer/encoderblock", f"{_VISION}.encoder.layers.{{layer}}"
    rules = [
        _Rule("PaliGemma/img/embedding/kernel", (f"{_VISION}.embeddings.patch_embedding.weight",), "conv"),
        _Rule("PaliGemma/img/embedding/bias", (f"{_VISION}.embeddings.patch_embedding.bias",), "same"),
        _Rule("PaliGemma/img/pos_embedding", (f"{_VISION}.embeddings.position_embedding.weight",), "squeeze"),
        _Rule("PaliGemma/img/Transformer/encoder_norm/scale", (f"{_VISION}.post_layernorm.weight",), "same"),
        _Rule("PaliGemma/img/Transformer/encoder_norm/bias", (f"{_VISION}.post_layernorm.bias",), "same"),
        _Rule("PaliGemma/img/head/kernel", (f"{_PALIGEMMA}.model.multi_modal_projector.linear.weight",), "linear"),
        _Rule("PaliGemma/img/head/bias", (f"{_PALIGEMMA}.model.multi_modal_projector.linear.bias",), "same"),
    ]
    for jax_norm, torch_norm in (("LayerNorm_0", "layer_norm1"), ("LayerNorm_1", "layer_norm2")):
        rules += [
            _Rule(f"{block}/{jax_norm}/scale", (f"{layer}.{torch_norm}.weight",), "same"),
            _Rule(f"{block}/{jax_norm}/bias", (f"{layer}.{torch_norm}.bias",), "same"),
        ]
    for jax_dense, torch_fc in (("Dense_0", "fc1"), ("Dense_1", "fc2")):
        rules += [
            _Rule(f"{block}/MlpBlock_0/{jax_dense}/kernel", (f"{layer}.mlp.{torch_fc}.weight",), "linear"),
            _Rule(f"{block}/MlpBlock_0/{jax_dense}/bias", (f"{layer}.mlp.{torch_fc}.bias",), "same"),
        ]
    mha = f"{block}/MultiHeadDotProductAttention_0"
    for jax_proj, torch_proj in (("query", "q_proj"), ("key", "k_proj"), ("value", "v_proj")):
        rules += [
            _Rule(f"{mha}/{jax_proj}/kernel", (f"{layer}.self_attn.{torch_proj}.weight",), "dense_heads", "vision"),
            _Rule(f"{mha}/{jax_proj}/bias", (f"{layer}.self_attn.{torch_proj}.bias",), "flat_heads", "vision"),
        ]
    rules += [
        _Rule(f"{mha}/out/kernel", (f"{layer}.self_attn.out_proj.weight",), "heads_out", "vision"),
        _Rule(f"{mha}/out/bias", (f"{layer}.self_attn.out_proj.bias",), "same"),
    ]
    return rules


def _head_rules() -> list[_Rule]:
    heads = {
        "action_in_proj": (),
        "action_out_proj": (),
        "time_mlp_in": ("pi05",),
        "time_mlp_out": ("pi05",),
        "state_proj": ("pi0",),
        "action_time_mlp_in": ("pi0",),
        "action_time_mlp_out": ("pi0",),
    }
    rules = []
    for name, when in heads.items():
        rules += [
            _Rule(f"{name}/kernel", (f"{name}.weight",), "linear", when=when),
            _Rule(f"{name}/bias", (f"{name}.bias",), "same", when=when),
        ]
    return rules


RULES: tuple[_Rule, ...] = (
    _Rule(_EMBEDDING, (EMBED_TOKENS,), "same"),
    *_gemma_rules("", _VLM),
    *_gemma_rules("_1", _EXPERT),
    *_vision_rules(),
    *_head_rules(),
)
_RULES_BY_PATH = {rule.jax_path: rule for rule in RULES}


def _expected(rule: _Rule, flags: set[str]) -> bool:
    return all(tag in flags for tag in rule.when)


# ----------------------------------------------------------------------------------------------
# Tensor maps: a rule bound to the shapes of one checkpoint
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class TensorMap:
    """One JAX leaf and the torch tensors it becomes, with the shapes of one checkpoint.

    `torch_names` lists one name per (layer, part), layer-major; every one has `torch_shape`.
    `aliases` are further torch names written with a copy of an unstacked, unsplit tensor
    (export only: the tied `lm_head`). `depth` / `parts` are the sizes of the leading layer
    axis and of the part axis that follows it, None where the leaf has none.
    """

    jax_path: str
    jax_shape: Shape
    kind: str
    torch_names: tuple[str, ...]
    torch_shape: Shape
    depth: int | None = None
    parts: int | None = None
    aliases: tuple[str, ...] = ()

    def _indices(self) -> list[tuple[int, ...]]:
        layers = [(l,) for l in range(self.depth)] if self.depth is not None else [()]
        parts = [(p,) for p in range(self.parts)] if self.parts is not None else [()]
        return [layer + part for layer in layers for part in parts]

    def to_torch(self, array: np.ndarray) -> Iterator[tuple[str, np.ndarray]]:
        """Yields (torch name, tensor) for the JAX leaf `array`; tensors may be views."""
        if tuple(array.shape) != self.jax_shape:
            raise CheckpointMismatchError(
                f"{self.jax_path}: expected {self.jax_shape}, found {tuple(array.shape)}"
            )
        forward = _TRANSFORMS[self.kind].to_torch
        for name, index in zip(self.torch_names, self._indices()):
            yield name, forward(array[index])
        for alias in self.aliases:
            yield alias, forward(array)

    def to_jax(self, read: Callable[[str], np.ndarray]) -> np.ndarray:
        """Assembles the JAX leaf from `read(torch name)`, one torch tensor at a time."""
        inverse = _TRANSFORMS[self.kind].to_jax
        piece_shape = self.jax_shape[(self.depth is not None) + (self.parts is not None):]
        out = None
        for name, index in zip(self.torch_names, self._indices()):
            tensor = read(name)
            if tuple(tensor.shape) != self.torch_shape:
                raise CheckpointMismatchError(
                    f"{name}: expected {self.torch_shape}, found {tuple(tensor.shape)}"
                )
            if out is None:
                out = np.empty(self.jax_shape, tensor.dtype)
            out[index] = inverse(tensor, piece_shape)
        return out


def _bind_to_torch(rule: _Rule, shape: Shape, prefix: str) -> TensorMap:
    """Binds `rule` to the JAX leaf shape `shape` (export direction)."""
    transform = _TRANSFORMS[rule.kind]
    parts = len(rule.torch_names) if len(rule.torch_names) > 1 else None
    lead = int(rule.stacked) + (parts is not None)
    want = f">= {lead}" if transform.rank is None else str(transform.rank + lead)
    if len(shape) < lead or (transform.rank is not None and len(shape) != transform.rank + lead):
        raise CheckpointMismatchError(f"{rule.jax_path}: expected rank {want}, found shape {shape}")
    depth = shape[0] if rule.stacked else None
    rest = shape[1:] if rule.stacked else shape
    if parts is not None:
        if rest[0] != parts:
            raise CheckpointMismatchError(
                f"{rule.jax_path}: expected {parts} parts on axis {int(rule.stacked)}, found shape {shape}"
            )
        rest = rest[1:]
    names = tuple(
        prefix + template.format(layer=layer)
        for layer in (range(depth) if depth is not None else [None])
        for template in rule.torch_names
    )
    return TensorMap(rule.jax_path, tuple(shape), rule.kind, names, transform.torch_shape(rest), depth, parts)


# ----------------------------------------------------------------------------------------------
# The generic rule for RAVEL's extensions and kept extra keys
# ----------------------------------------------------------------------------------------------


def _generic_name(parts: list[str], shape: Shape, linear_from: str, linear_to: str, where: str):
    """(kind, renamed parts): a final 2-D `linear_from` becomes `linear_to`, transposed.

    A 2-D leaf already named `linear_to` is refused: it would read back as `linear_from`.
    """
    if parts[-1] == linear_to and len(shape) == 2:
        raise CheckpointError(
            f"{where}: a 2-D leaf named {linear_to!r} cannot be mapped (it would read back as {linear_from!r})"
        )
    if parts[-1] == linear_from and len(shape) == 2:
        return "linear", parts[:-1] + [linear_to]
    return "same", parts


def _generic_to_torch(path: str, shape: Shape, prefix: str) -> TensorMap:
    parts = path.split("/")
    if any(not part or "." in part for part in parts):
        raise CheckpointError(f"{path}: a path component is empty or contains '.', no torch name fits")
    kind, parts = _generic_name(parts, shape, "kernel", "weight", path)
    name = prefix + ".".join(parts)
    return TensorMap(path, tuple(shape), kind, (name,), _TRANSFORMS[kind].torch_shape(tuple(shape)))


def _generic_to_jax(name: str, stripped: str, shape: Shape) -> TensorMap:
    kind, parts = _generic_name(stripped.split("."), shape, "weight", "kernel", name)
    jax_shape = _TRANSFORMS[kind].jax_shape(tuple(shape), None)
    return TensorMap("/".join(parts), jax_shape, kind, (name,), tuple(shape))


def _is_extension(path: str) -> bool:
    return path.split("/", 1)[0] in EXTENSION_NAMES


# ----------------------------------------------------------------------------------------------
# Plans
# ----------------------------------------------------------------------------------------------


@dataclasses.dataclass(frozen=True)
class ExportPlan:
    """Everything `to-pytorch` writes: tensor maps (one per JAX leaf) plus zero tensors."""

    maps: tuple[TensorMap, ...]
    zeros: tuple[tuple[str, Shape], ...]

    def entries(self, dtype_of: Callable[[str], np.dtype]) -> list[tuple[str, np.dtype, Shape]]:
        """(torch name, dtype, shape) of every output tensor; `dtype_of(jax path)` per leaf."""
        out = []
        for m in self.maps:
            dtype = dtype_of(m.jax_path)
            out += [(name, dtype, m.torch_shape) for name in m.torch_names + m.aliases]
        out += [(name, dtype_of(_EMBEDDING), shape) for name, shape in self.zeros]
        return out


def _flags_from_jax(paths) -> set[str]:
    pi05 = "time_mlp_in/kernel" in paths
    pi0 = "action_time_mlp_in/kernel" in paths
    if pi05 == pi0:
        raise CheckpointError(
            "not an openpi pi0 / pi0.5 parameter tree: expected exactly one of "
            f"time_mlp_in/kernel (pi0.5) and action_time_mlp_in/kernel (pi0), found {'both' if pi0 else 'neither'}"
        )
    fused = "PaliGemma/llm/layers/attn/qkv_einsum/w" in paths
    return {"pi05" if pi05 else "pi0", "fused" if fused else "unfused"}


def plan_export(metadata: Metadata, prefix: str = "", keep_extra: bool = False) -> ExportPlan:
    """Plans JAX -> torch for a checkpoint whose leaves are `metadata` {path: (shape, dtype)}.

    Raises CheckpointMismatchError listing missing openpi leaves, CheckpointError for unknown
    extra leaves (unless `keep_extra`) and CheckpointMismatchError for a leaf of the wrong rank.
    """
    flags = _flags_from_jax(metadata)
    missing = [r.jax_path for r in RULES if _expected(r, flags) and r.jax_path not in metadata]
    if missing:
        raise CheckpointMismatchError(
            f"{len(missing)} parameters missing from the checkpoint: {', '.join(missing)}"
        )
    unknown = [p for p in metadata if p not in _RULES_BY_PATH and not _is_extension(p)]
    if unknown and not keep_extra:
        raise CheckpointError(
            f"{len(unknown)} unknown parameters (not openpi's, not {'/'.join(EXTENSION_NAMES)}): "
            f"{', '.join(unknown)}; pass keep_extra (--keep-extra) to carry them"
        )
    maps = []
    for path, (shape, _) in metadata.items():
        if path in _RULES_BY_PATH:
            maps.append(_bind_to_torch(_RULES_BY_PATH[path], tuple(shape), prefix))
        elif _is_extension(path):
            maps.append(_generic_to_torch(path, tuple(shape), prefix + EXTENSION_PREFIX))
        else:
            maps.append(_generic_to_torch(path, tuple(shape), prefix))
    maps = [
        dataclasses.replace(m, aliases=(prefix + PALIGEMMA_LM_HEAD,)) if m.jax_path == _EMBEDDING else m
        for m in maps
    ]
    vocab = metadata[_EMBEDDING][0][0]
    expert_width = metadata[_EXPERT_MLP_OUT][0][-1]
    _check_unique([name for m in maps for name in m.torch_names + m.aliases])
    return ExportPlan(tuple(maps), ((prefix + EXPERT_LM_HEAD, (vocab, expert_width)),))


def _check_unique(names: list[str]) -> None:
    seen, clashes = set(), set()
    for name in names:
        (clashes if name in seen else seen).add(name)
    if clashes:
        raise CheckpointError(f"several parameters map to the torch names {sorted(clashes)}")


def strip_prefix(names) -> str:
    """The prefix every torch name carries: LEROBOT_PREFIX if all have it, '' if none do."""
    names = list(names)
    prefixed = [n.startswith(LEROBOT_PREFIX) for n in names]
    if all(prefixed) and names:
        return LEROBOT_PREFIX
    if any(prefixed):
        example = next(n for n, p in zip(names, prefixed) if not p)
        raise CheckpointError(
            f"some tensor names start with {LEROBOT_PREFIX!r} (LeRobot) and some do not, e.g. {example!r}"
        )
    return ""


@dataclasses.dataclass(frozen=True)
class HeadLayout:
    """What torch shapes do not tell: the Gemma head_dim and the SigLIP head count."""

    head_dim: int
    vision_heads: int
    source: str

    def split(self, family: str, rows: int, name: str) -> tuple[int, int]:
        """(heads, head_dim) of a flattened head axis of `rows` for "gemma" or "vision"."""
        if family == "gemma":
            if rows % self.head_dim == 0:
                return rows // self.head_dim, self.head_dim
            what = f"heads of head_dim {self.head_dim}"
        else:
            if rows % self.vision_heads == 0:
                return self.vision_heads, rows // self.vision_heads
            what = f"{self.vision_heads} SigLIP heads"
        raise CheckpointMismatchError(f"{name}: {rows} rows do not split into {what} ({self.source})")


def plan_import(tensors: Metadata, heads: HeadLayout, keep_extra: bool = False) -> list[TensorMap]:
    """Plans torch -> JAX for a file whose tensors are `tensors` {name: (shape, dtype)}.

    Names may carry LeRobot's `model.` prefix (all or none). The lm_heads are ignored except as
    the fallback for a missing `embed_tokens`. Raises CheckpointMismatchError for missing tensors
    or inconsistent shapes, CheckpointError for unknown extra tensors (unless `keep_extra`).
    """
    prefix = strip_prefix(tensors)
    shapes = {name[len(prefix):]: tuple(shape) for name, (shape, _) in tensors.items()}
    pi05, pi0 = "time_mlp_in.weight" in shapes, "action_time_mlp_in.weight" in shapes
    if pi05 == pi0:
        raise CheckpointError(
            "not a pi0 / pi0.5 state dict: expected exactly one of time_mlp_in.weight (pi0.5) and "
            f"action_time_mlp_in.weight (pi0), found {'both' if pi0 else 'neither'}"
        )
    if EMBED_TOKENS not in shapes and PALIGEMMA_LM_HEAD in shapes:
        shapes[EMBED_TOKENS] = shapes.pop(PALIGEMMA_LM_HEAD)
        file_name = {EMBED_TOKENS: prefix + PALIGEMMA_LM_HEAD}
    else:
        file_name = {}
    flags = {"pi05" if pi05 else "pi0", _fused_flag(shapes, heads)}
    maps, missing, used = [], [], {PALIGEMMA_LM_HEAD, EXPERT_LM_HEAD}
    for rule in RULES:
        if not _expected(rule, flags):
            continue
        names = _layer_names(rule, shapes)
        absent = [n for n in names if n not in shapes]
        if absent:
            missing += absent
            continue
        used.update(names)
        maps.append(_bind_to_jax(rule, names, shapes, heads, prefix, file_name))
    if missing:
        raise CheckpointMismatchError(
            f"{len(missing)} tensors missing from the state dict: {', '.join(prefix + n for n in missing)}"
        )
    unknown = []
    for name in shapes:
        if name in used:
            continue
        if name.startswith(EXTENSION_PREFIX) and _is_extension(name[len(EXTENSION_PREFIX):].replace(".", "/")):
            maps.append(_generic_to_jax(prefix + name, name[len(EXTENSION_PREFIX):], shapes[name]))
        elif keep_extra:
            maps.append(_generic_to_jax(prefix + name, name, shapes[name]))
        else:
            unknown.append(prefix + name)
    if unknown:
        raise CheckpointError(
            f"{len(unknown)} unknown tensors (not openpi's, not {EXTENSION_PREFIX}"
            f"{{{','.join(EXTENSION_NAMES)}}}): {', '.join(unknown)}; "
            "pass keep_extra (--keep-extra) to carry them"
        )
    paths = [m.jax_path for m in maps]
    if len(set(paths)) != len(paths):
        raise CheckpointError(f"several tensors map to the same JAX path: {sorted(p for p in paths if paths.count(p) > 1)}")
    return maps


def _fused_flag(shapes: Mapping[str, Shape], heads: HeadLayout) -> str:
    """'fused' when the VLM has as many kv heads as query heads (openpi's qkv_einsum)."""
    q, k = (f"{_VLM}.layers.0.self_attn.{p}_proj.weight" for p in "qk")
    if q not in shapes or k not in shapes:
        return "unfused"  # reported as missing tensors by the caller
    n = heads.split("gemma", shapes[q][0], q)[0]
    kv = heads.split("gemma", shapes[k][0], k)[0]
    return "fused" if n == kv else "unfused"


def _layer_names(rule: _Rule, shapes: Mapping[str, Shape]) -> list[str]:
    """All torch names of `rule`, over as many layers as the first name has consecutively."""
    if not rule.stacked:
        return list(rule.torch_names)
    depth = 0
    while rule.torch_names[0].format(layer=depth) in shapes:
        depth += 1
    return [t.format(layer=l) for l in range(max(depth, 1)) for t in rule.torch_names]


def _bind_to_jax(rule, names, shapes, heads: HeadLayout, prefix, file_name) -> TensorMap:
    transform = _TRANSFORMS[rule.kind]
    torch_shape = shapes[names[0]]
    for name in names:
        if shapes[name] != torch_shape:
            raise CheckpointMismatchError(
                f"{prefix}{name}: expected {torch_shape} like {prefix}{names[0]}, found {shapes[name]}"
            )
    if transform.torch_rank is not None and len(torch_shape) != transform.torch_rank:
        raise CheckpointMismatchError(
            f"{prefix}{names[0]}: expected rank {transform.torch_rank}, found shape {torch_shape}"
        )
    piece = transform.jax_shape(torch_shape, lambda rows: heads.split(rule.heads, rows, prefix + names[0]))
    parts = len(rule.torch_names) if len(rule.torch_names) > 1 else None
    depth = len(names) // len(rule.torch_names) if rule.stacked else None
    lead = (() if depth is None else (depth,)) + (() if parts is None else (parts,))
    file_names = tuple(file_name.get(n, prefix + n) for n in names)
    return TensorMap(rule.jax_path, lead + piece, rule.kind, file_names, torch_shape, depth, parts)


# ----------------------------------------------------------------------------------------------
# Configuration records
# ----------------------------------------------------------------------------------------------

RAVEL_CONFIG_KEY = "ravel_config"


def config_to_json(config: Pi0Config) -> str:
    """The full `Pi0Config` as JSON (stored in the safetensors metadata under `ravel_config`)."""
    return json.dumps(dataclasses.asdict(config), sort_keys=True)


def config_from_json(text: str, source: str) -> Pi0Config:
    """Inverse of `config_to_json`; `source` names the file in errors."""
    try:
        fields = json.loads(text)
        fields["vlm"] = GemmaConfig(**fields["vlm"])
        fields["expert"] = GemmaConfig(**fields["expert"])
        fields["vision"] = SiglipConfig(**fields["vision"])
        fields["image_keys"] = tuple(fields["image_keys"])
        return Pi0Config(**fields)
    except (json.JSONDecodeError, KeyError, TypeError, ValueError) as e:
        raise CheckpointError(f"{source}: malformed {RAVEL_CONFIG_KEY} record: {e}") from None


def _variant_name(gemma: GemmaConfig) -> str | None:
    return next((name for name, v in GEMMA_VARIANTS.items() if v == gemma), None)


def openpi_config_json(config: Pi0Config, precision: str) -> dict:
    """config.json as openpi's converter writes it (variant names only for preset sizes)."""
    out = {"action_dim": config.action_dim, "action_horizon": config.action_horizon, "precision": precision}
    for key, gemma in (("paligemma_variant", config.vlm), ("action_expert_variant", config.expert)):
        if _variant_name(gemma) is not None:
            out[key] = _variant_name(gemma)
    return out


def lerobot_config_json(config: Pi0Config, precision: str) -> dict:
    """config.json in LeRobot's PI05Config / PI0Config form (variant names only for presets)."""
    out = {
        "type": "pi05" if config.pi05 else "pi0",
        "chunk_size": config.action_horizon,
        "n_action_steps": config.action_horizon,
        "max_action_dim": config.action_dim,
        "max_state_dim": config.action_dim,
        "tokenizer_max_length": config.max_token_len,
        "dtype": precision,
    }
    for key, gemma in (("paligemma_variant", config.vlm), ("action_expert_variant", config.expert)):
        if _variant_name(gemma) is not None:
            out[key] = _variant_name(gemma)
    return out


def head_layout(metadata: Mapping[str, str], config_json: dict | None, source: str) -> HeadLayout:
    """The head split of a torch checkpoint: from our `ravel_config` record in the safetensors
    metadata, else from the `paligemma_variant` of an openpi / LeRobot config.json (whose
    SigLIP is always So400m/14). Raises CheckpointError when neither is there."""
    if RAVEL_CONFIG_KEY in metadata:
        config = config_from_json(metadata[RAVEL_CONFIG_KEY], source)
        return HeadLayout(config.vlm.head_dim, config.vision.num_heads, f"{RAVEL_CONFIG_KEY} in {source}")
    variant = (config_json or {}).get("paligemma_variant")
    if variant not in GEMMA_VARIANTS:
        raise CheckpointError(
            f"{source}: cannot tell the attention head sizes: the file has no {RAVEL_CONFIG_KEY} "
            f"metadata and config.json names no known paligemma_variant (found {variant!r}; "
            f"known: {sorted(GEMMA_VARIANTS)})"
        )
    return HeadLayout(
        GEMMA_VARIANTS[variant].head_dim,
        SIGLIP_VARIANTS["So400m/14"].num_heads,
        f"paligemma_variant {variant!r} in config.json, SigLIP So400m/14",
    )


def non_weight_fields(metadata: Mapping[str, str], config_json: dict | None, source: str) -> dict:
    """Pi0Config fields the weights do not fix (horizon, token length), where recorded."""
    if RAVEL_CONFIG_KEY in metadata:
        config = config_from_json(metadata[RAVEL_CONFIG_KEY], source)
        return {"action_horizon": config.action_horizon, "max_token_len": config.max_token_len}
    config_json = config_json or {}
    fields = {}
    horizon = config_json.get("action_horizon", config_json.get("chunk_size"))
    if horizon is not None:
        fields["action_horizon"] = int(horizon)
    if "tokenizer_max_length" in config_json:
        fields["max_token_len"] = int(config_json["tokenizer_max_length"])
    return fields


# ----------------------------------------------------------------------------------------------
# Conversion of whole checkpoints
# ----------------------------------------------------------------------------------------------

SAFETENSORS_NAME = "model.safetensors"
CONFIG_NAME = "config.json"


def export_checkpoint(
    ckpt_dir,
    out_dir,
    *,
    lerobot: bool = False,
    dtype=None,
    keep_extra: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    **config_fields,
) -> pathlib.Path:
    """openpi checkpoint (`<ckpt>/params` + `<ckpt>/assets`) -> PyTorch directory.

    Writes `<out_dir>/model.safetensors` (openpi's PyTorch names, under `model.` when `lerobot`),
    `<out_dir>/config.json` (openpi's form, or LeRobot's PI05Config / PI0Config form when
    `lerobot`) and a copy of `assets/` and of `ravel.json` (whose horizon and prompt length
    are then the defaults of `config_fields`). `dtype` (None: as stored) casts every tensor. The full
    `Pi0Config` is recorded in the safetensors metadata under `ravel_config`; `config_fields`
    sets what the weights do not fix (`action_horizon`, `max_token_len`). Leaves stream one at a
    time from the orbax store into the file. Everything is checked before anything is written;
    the directory appears complete or not at all, and an existing `out_dir` is an error unless
    `overwrite`.
    """
    ckpt_dir = pathlib.Path(ckpt_dir)
    params_dir = ckpt_dir / openpi.PARAMS_KEY
    if not params_dir.is_dir():
        raise CheckpointError(f"{ckpt_dir}: no {openpi.PARAMS_KEY}/ directory (not an openpi checkpoint)")
    record = read_training_record(ckpt_dir)
    if record is not None:
        config_fields = {
            **config_fields,
            **reconcile(
                record,
                training_record_path(ckpt_dir),
                action_horizon=config_fields.get("action_horizon"),
                max_token_len=config_fields.get("max_token_len"),
            ),
        }
    metadata = openpi.param_metadata(params_dir)
    config = openpi.infer_config(metadata, **config_fields)
    plan = plan_export(metadata, LEROBOT_PREFIX if lerobot else "", keep_extra)
    out_dtype = None if dtype is None else np.dtype(dtype)

    def dtype_of(path: str) -> np.dtype:
        return out_dtype if out_dtype is not None else metadata[path][1]

    precision = dtype_of(_EMBEDDING).name
    config_json = (lerobot_config_json if lerobot else openpi_config_json)(config, precision)
    assets = openpi.list_assets(ckpt_dir)
    maps = {m.jax_path: m for m in plan.maps}
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise CheckpointError(f"{out_dir}: already exists (pass --overwrite to replace it)")

    def fill(staged: pathlib.Path) -> None:
        staged.mkdir()
        writer = SafetensorsWriter(
            staged / SAFETENSORS_NAME,
            plan.entries(dtype_of),
            {"format": "pt", RAVEL_CONFIG_KEY: config_to_json(config)},
        )
        try:
            leaves = openpi.iter_params(params_dir, out_dtype, restore_type=np.ndarray)
            for path, array in tqdm(leaves, total=len(maps), desc="to-pytorch", disable=not progress):
                for name, tensor in maps[path].to_torch(np.asarray(array)):
                    writer.write(name, tensor)
            for name, _ in plan.zeros:
                writer.write_zeros(name)
        except BaseException:
            writer.abort()
            raise
        writer.close()
        (staged / CONFIG_NAME).write_text(json.dumps(config_json, indent=2) + "\n")
        _copy_assets(assets, staged)
        if record is not None:
            write_training_record(staged, record)

    return openpi._staged_write(out_dir, overwrite, fill)


def _copy_assets(assets: Mapping[str, pathlib.Path], root: pathlib.Path) -> None:
    for asset_id, file in assets.items():
        target = root / "assets" / asset_id / file.name
        target.parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(file, target)


def _torch_source(path) -> tuple[pathlib.Path, pathlib.Path, dict | None]:
    """(safetensors file, its directory, parsed config.json or None) for a file or directory."""
    path = pathlib.Path(path)
    file = path / SAFETENSORS_NAME if path.is_dir() else path
    if not file.is_file():
        raise CheckpointError(f"{path}: no {SAFETENSORS_NAME} (not a PyTorch checkpoint directory)")
    config_file = file.parent / CONFIG_NAME
    config_json = None
    if config_file.is_file():
        try:
            config_json = json.loads(config_file.read_text())
        except (UnicodeDecodeError, json.JSONDecodeError) as e:
            raise CheckpointError(f"{config_file}: not valid JSON: {e}") from None
        if not isinstance(config_json, dict):
            raise CheckpointError(f"{config_file}: expected a JSON object")
    return file, file.parent, config_json


@dataclasses.dataclass(frozen=True)
class TorchCheckpoint:
    """A PyTorch checkpoint planned for import: its file, the maps and the config they imply."""

    file: pathlib.Path
    directory: pathlib.Path
    prefix: str
    maps: tuple[TensorMap, ...]
    config: Pi0Config


def plan_torch_checkpoint(
    path, keep_extra: bool = False, heads: HeadLayout | None = None
) -> TorchCheckpoint:
    """Reads the header (no tensor data) of a PyTorch checkpoint and plans its import.

    `heads` overrides the head split that `head_layout` would find in the file's metadata or
    config.json (needed for files that record neither, such as openpi's converter output).
    """
    file, directory, config_json = _torch_source(path)
    with SafetensorsReader(file) as reader:
        heads = heads or head_layout(reader.metadata, config_json, str(file))
        maps = plan_import(reader.tensors, heads, keep_extra)
        dtypes = {m.jax_path: reader.tensors[m.torch_names[0]][1] for m in maps}
        fields = non_weight_fields(reader.metadata, config_json, str(file))
        prefix = strip_prefix(reader.tensors)
    jax_metadata = {m.jax_path: (m.jax_shape, dtypes[m.jax_path]) for m in maps}
    try:
        config = openpi.infer_config(jax_metadata, **fields)
    except ValueError as e:
        raise CheckpointMismatchError(f"{file}: inconsistent sizes: {e}") from None
    return TorchCheckpoint(file, directory, prefix, tuple(maps), config)


def import_checkpoint(
    source,
    out_dir,
    *,
    dtype=None,
    keep_extra: bool = False,
    overwrite: bool = False,
    progress: bool = True,
    heads: HeadLayout | None = None,
) -> pathlib.Path:
    """PyTorch checkpoint (directory with model.safetensors, or the file) -> openpi checkpoint.

    Accepts openpi's PyTorch layout and LeRobot's (`model.` prefix). Writes `<out_dir>/params`
    (orbax, pure dict, numpy leaves) and copies `assets/` and `ravel.json` found beside the
    safetensors file.
    `dtype` (None: as stored) casts every leaf; `heads` as in `plan_torch_checkpoint`. Streams:
    each JAX leaf is assembled from its torch tensors only when `openpi.write_params` stores it
    (an `openpi.LazyLeaf`) and is released before the next, so the weights are never held
    whole. Checks everything before writing; atomic like `export_checkpoint`.
    """
    plan = plan_torch_checkpoint(source, keep_extra, heads)
    out_dir = pathlib.Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise CheckpointError(f"{out_dir}: already exists (pass --overwrite to replace it)")
    assets = openpi.list_assets(plan.directory)
    record = read_training_record(plan.directory)
    with SafetensorsReader(plan.file) as reader:
        leaves = {m.jax_path: _lazy_leaf(m, reader, dtype) for m in plan.maps}
        return openpi.write_checkpoint(
            out_dir, openpi.unflatten(leaves), assets, overwrite=overwrite, progress=progress,
            training_record=record,
        )


def _lazy_leaf(m: TensorMap, reader: SafetensorsReader, dtype) -> openpi.LazyLeaf:
    """The JAX leaf of `m`, read from `reader` (cast to `dtype` unless None) when loaded."""
    stored = reader.tensors[m.torch_names[0]][1]
    out_dtype = stored if dtype is None else np.dtype(dtype)

    def load() -> np.ndarray:
        leaf = m.to_jax(reader.read)
        return leaf if leaf.dtype == out_dtype else leaf.astype(out_dtype)

    return openpi.LazyLeaf(m.jax_shape, out_dtype, load)


@dataclasses.dataclass(frozen=True)
class Inspection:
    """What `inspect` reports about a checkpoint of either format."""

    format: str
    path: pathlib.Path
    config: Pi0Config
    num_params: int  # in the JAX layout (what the model uses)
    num_tensors: int  # leaves (JAX) or tensors (PyTorch file)
    dtypes: tuple[str, ...]
    extensions: tuple[str, ...]  # RAVEL additions and kept extra keys (JAX paths)
    training_record: TrainingRecord | None = None  # the checkpoint's ravel.json


def inspect_checkpoint(path, heads: HeadLayout | None = None) -> Inspection:
    """Inspects an openpi checkpoint, its `params/` directory, or a PyTorch checkpoint.

    `heads` as in `plan_torch_checkpoint` (PyTorch files only)."""
    path = pathlib.Path(path)
    params_dir = path / openpi.PARAMS_KEY if (path / openpi.PARAMS_KEY).is_dir() else path
    if params_dir.is_dir() and (params_dir / "_METADATA").is_file():
        metadata = openpi.param_metadata(params_dir)
        shapes = {p: shape for p, (shape, _) in metadata.items()}
        record = read_training_record(params_dir.parent)
        fields = (
            {}
            if record is None
            else {"action_horizon": record.action_horizon, "max_token_len": record.max_token_len}
        )
        return Inspection(
            "openpi (orbax params)",
            path,
            openpi.infer_config(metadata, **fields),
            sum(math.prod(s) for s in shapes.values()),
            len(shapes),
            tuple(sorted({dt.name for _, dt in metadata.values()})),
            tuple(p for p in shapes if p not in _RULES_BY_PATH),
            record,
        )
    if path.is_dir() and not (path / SAFETENSORS_NAME).is_file():
        raise CheckpointError(
            f"{path}: neither an openpi checkpoint (params/), an orbax params directory "
            f"(_METADATA) nor a PyTorch checkpoint ({SAFETENSORS_NAME})"
        )
    plan = plan_torch_checkpoint(path, keep_extra=True, heads=heads)
    with SafetensorsReader(plan.file) as reader:
        dtypes = tuple(sorted({dt.name for _, dt in reader.tensors.values()}))
        num_tensors = len(reader.tensors)
    layout = "LeRobot PI05Policy (model. prefix)" if plan.prefix else "openpi PyTorch"
    return Inspection(
        f"{layout} safetensors",
        plan.file,
        plan.config,
        sum(math.prod(m.jax_shape) for m in plan.maps),
        num_tensors,
        dtypes,
        tuple(m.jax_path for m in plan.maps if m.jax_path not in _RULES_BY_PATH),
        read_training_record(plan.directory),
    )

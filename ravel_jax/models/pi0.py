"""pi0 and pi0.5 (openpi's `Pi0`): SigLIP + two-expert Gemma + action heads, in Flax NNX.

Axis letters: B batch, P prefix length (images x 256 + text), H action horizon (suffix tokens
that carry actions), T suffix length (H, plus the state token for pi0), A action dim (32),
D VLM width, E expert width.

Flow time follows `ravel_jax.flow`: openpi's clock, t = 1 noise, t = 0 clean. Every time argument
may be one time per sample, [B], as openpi uses it, or one time per action token, [B, H], as the
rolling buffer needs (all h actions of a slot share one time). With equal per-token times the
per-token path is the same computation as the per-sample one.

The parameter tree of `Pi0` is openpi's pure-dict tree, path for path: `PaliGemma/img/...`,
`PaliGemma/llm/...`, `action_in_proj`, `action_out_proj`, and `time_mlp_in/out` (pi0.5) or
`state_proj`, `action_time_mlp_in/out` (pi0). RAVEL's offset encoder adds `offset_mlp_in/out`;
its Fast Observation Pathway (`ravel_jax.models.fop`) adds the `fop` subtree, and `velocity` /
`velocity_joint` then take the current observation as a `FopObservation`.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Sequence

import jax
import jax.numpy as jnp
from flax import nnx

from ravel_jax import flow
from ravel_jax.config import Pi0Config
from ravel_jax.errors import ObservationError
from ravel_jax.models.fop import FastObservationPathway, FopObservation
from ravel_jax.models.gemma import Gemma, KVCache, Modulation, PrefixMask
from ravel_jax.models.linear import Dense
from ravel_jax.models.siglip import Siglip

Array = jax.Array


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class PrefixContext:
    """The VLM context of one observation: what the action expert attends to.

    kv_cache: KVCache, kv [L, B, 2, P, K, Hd] in the activation dtype (k, after RoPE, then v).
    prefix_mask: [B, P] bool, which prefix tokens are valid.
    """

    kv_cache: KVCache
    prefix_mask: Array


def make_attn_mask(input_mask: Array, ar_mask: Array) -> Array:
    """Prefix-LM mask: query i sees key j iff cumsum(ar)[j] <= cumsum(ar)[i] and both are valid.

    input_mask: [B, N] bool; ar_mask: [N] or [B, N] bool. Returns [B, N, N] bool.
    """
    ar_mask = jnp.broadcast_to(ar_mask, input_mask.shape)
    cumsum = jnp.cumsum(ar_mask.astype(jnp.int32), axis=1)
    attn = cumsum[:, None, :] <= cumsum[:, :, None]
    valid = input_mask[:, None, :] & input_mask[:, :, None]
    return attn & valid


class PaliGemma(nnx.Module):
    def __init__(self, config: Pi0Config, *, rngs: nnx.Rngs):
        dtype = jnp.dtype(config.dtype)
        self.llm = Gemma(
            [config.vlm, config.expert],
            config.vocab_size,
            adarms=[False, config.pi05],
            rngs=rngs,
            dtype=dtype,
        )
        self.img = Siglip(config.vision, config.vlm.width, rngs=rngs, dtype=dtype)


def siglip_tokens(siglip, images: Sequence[Array]) -> list[Array]:
    """`Pi0.embed_images` with the SigLIP tower `siglip` (a Pi0's `PaliGemma.img`) alone:
    tokens [B, P_img, D] of each camera batch images[c] [B, 224, 224, 3], the C batches as one."""
    tokens = siglip(jnp.concatenate(list(images), axis=0))
    return list(jnp.split(tokens, len(images), axis=0))


class Pi0(nnx.Module):
    """openpi's pi0 / pi0.5 with per-token flow time and optional RAVEL offset conditioning."""

    def __init__(self, config: Pi0Config, *, rngs: nnx.Rngs):
        self.config = config
        e = config.expert.width
        self.PaliGemma = PaliGemma(config, rngs=rngs)
        self.action_in_proj = Dense(config.action_dim, e, rngs=rngs)
        if config.pi05:
            self.time_mlp_in = Dense(e, e, rngs=rngs)
            self.time_mlp_out = Dense(e, e, rngs=rngs)
        else:
            self.state_proj = Dense(config.action_dim, e, rngs=rngs)
            self.action_time_mlp_in = Dense(2 * e, e, rngs=rngs)
            self.action_time_mlp_out = Dense(e, e, rngs=rngs)
        if config.offset_conditioning:
            self.offset_mlp_in = Dense(e, e, rngs=rngs)
            self.offset_mlp_out = Dense(e, e, rngs=rngs, zero_init=True)
        self.action_out_proj = Dense(e, config.action_dim, rngs=rngs)
        if config.fop is not None:
            self.fop = FastObservationPathway(config, rngs=rngs)

    # -- prefix ------------------------------------------------------------------------------

    def embed_images(self, images: Sequence[Array]) -> list[Array]:
        """SigLIP tokens [B, P_img, D] of each of C camera batches images[c] [B, 224, 224, 3].

        The C batches go through SigLIP as one batch of C * B images: one pass over its weights
        instead of C, per image the computation of openpi's camera-by-camera loop."""
        return siglip_tokens(self.PaliGemma.img, images)

    def embed_prefix(self, obs, image_tokens: Sequence[Array] | None = None) -> tuple[Array, Array, Array]:
        """Image tokens of every camera, then text. Returns tokens [B, P, D], input mask [B, P],
        ar mask [P] (all False: the prefix attends bidirectionally). `image_tokens`: obs's
        cameras' `embed_images` tokens where they were computed apart (a prefill in two
        executables), else None."""
        keys = self.config.image_keys
        if image_tokens is None:
            tokens = self.embed_images([obs.images[k] for k in keys])
        elif len(image_tokens) != len(keys):
            raise ValueError(f"image_tokens: expected one array per camera {keys}, found {len(image_tokens)}")
        else:
            tokens = list(image_tokens)
        masks = [
            jnp.repeat(obs.image_masks[k][:, None], t.shape[1], axis=1) for k, t in zip(keys, tokens)
        ]
        tokens.append(self.PaliGemma.llm.embed(obs.tokenized_prompt))
        masks.append(obs.tokenized_prompt_mask)
        input_mask = jnp.concatenate(masks, axis=1)
        ar_mask = jnp.zeros((input_mask.shape[1],), jnp.bool_)
        return jnp.concatenate(tokens, axis=1), input_mask, ar_mask

    def encode_prefix(self, obs, image_tokens: Sequence[Array] | None = None) -> tuple[PrefixContext, Array]:
        """The prefill: returns the PrefixContext and the VLM's final-normed outputs [B, P, D]
        (`image_tokens` as `embed_prefix`'s)."""
        tokens, input_mask, _ = self.embed_prefix(obs, image_tokens)
        # Every ar flag is off: the mask is make_attn_mask's valid[t] & valid[s], kept as the
        # validity for the prefill's attention kernel where the model runs it.
        mask = PrefixMask(input_mask)
        positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1
        (prefix_out, _), kv = self.PaliGemma.llm([tokens, None], positions, mask)
        return PrefixContext(kv_cache=kv, prefix_mask=input_mask), prefix_out

    def prefill(self, obs, image_tokens: Sequence[Array] | None = None) -> PrefixContext:
        return self.encode_prefix(obs, image_tokens)[0]

    # -- suffix ------------------------------------------------------------------------------

    def offset_embedding(self, offset: Array) -> Array:
        """RAVEL's temporal-offset embedding, offset delta [B] or [B, H] -> [..., E] float32."""
        emb = flow.posemb_sincos(offset, self.config.expert.width)
        return self.offset_mlp_out(jax.nn.swish(self.offset_mlp_in(emb)))

    def time_conditioning(self, time: Array) -> Array:
        """pi0.5's adaRMS conditioning of flow time: swish(time_mlp_out(swish(time_mlp_in(
        posemb(t))))), time [...] -> [..., E]. The offset embedding adds to it."""
        time_emb = flow.posemb_sincos(time, self.config.expert.width)
        return jax.nn.swish(self.time_mlp_out(jax.nn.swish(self.time_mlp_in(time_emb))))

    def expert_modulation(self, cond: Array, dtype=jnp.float32, *, bias: bool = True) -> Modulation:
        """The action expert's adaRMS modulations of conditioning cond [*lead, E] (pi0.5)."""
        return self.PaliGemma.llm.modulation(1, cond, dtype, bias=bias)

    def embed_suffix(
        self, state: Array | None, x_t: Array, time: Array, offset: Array | None = None
    ) -> tuple[Array, Array, Array, Array | None]:
        """Action tokens (and pi0's state token) with their flow-time conditioning.

        Args:
          state: [B, A] normalised robot state, read only by pi0 (its state token); pi0.5 takes
            the state through the prompt and ignores this (None is fine).
          x_t: [B, H, A] noisy actions at `time`.
          time: [B] (one time per sample) or [B, H] (one per action token), openpi's clock.
          offset: RAVEL's normalised temporal offset delta, [B] or [B, H]; needs
            `offset_conditioning`. None means the base model.

        Returns:
          tokens [B, T, E], input mask [B, T], ar mask [T], adaRMS cond ([B, E] or [B, H, E]
          for pi0.5, None for pi0).
        """
        config = self.config
        batch, horizon = x_t.shape[:2]
        if offset is not None and not config.offset_conditioning:
            raise ValueError("an offset was given, but the model has no offset encoder")
        action_tokens = self.action_in_proj(x_t)
        if config.pi05:
            cond = self.time_conditioning(time)
            if offset is not None:
                if offset.ndim < time.ndim:
                    # One offset per token: the MLP then runs as GEMMs of H rows, where XLA
                    # computes a single row as a product written out in float32 and summed
                    # (two launches and 8 MB per Dense at pi0.5 size).
                    offset = jnp.broadcast_to(offset[:, None], time.shape)
                offset_emb = self.offset_embedding(offset)
                cond = cond + (offset_emb[:, None, :] if offset_emb.ndim < cond.ndim else offset_emb)
            tokens = action_tokens
            ar_mask = jnp.arange(horizon) == 0
        else:
            time_emb = flow.posemb_sincos(time, config.expert.width)
            if time_emb.ndim == 2:
                time_emb = jnp.broadcast_to(time_emb[:, None, :], (batch, horizon, time_emb.shape[-1]))
            hidden = self.action_time_mlp_in(jnp.concatenate([action_tokens, time_emb], axis=-1))
            if offset is not None:
                offset_emb = self.offset_embedding(offset)
                hidden = hidden + (offset_emb[:, None, :] if offset_emb.ndim == 2 else offset_emb)
            action_time_tokens = self.action_time_mlp_out(jax.nn.swish(hidden))
            if state is None:
                raise ValueError("pi0 needs the robot state for its state token")
            state_token = self.state_proj(state)[:, None, :]
            tokens = jnp.concatenate([state_token, action_time_tokens], axis=1)
            cond = None
            ar_mask = jnp.arange(horizon + 1) <= 1
        input_mask = jnp.ones((batch, tokens.shape[1]), jnp.bool_)
        return tokens, input_mask, ar_mask, cond

    def fop_adapters(self, fop_obs: FopObservation | None) -> Sequence[tuple[int, Callable]]:
        """The (layer, adapter) pairs for `Gemma(adapters=...)` from the current observation;
        () for a model without FOP."""
        if self.config.fop is None:
            if fop_obs is not None:
                raise ObservationError("a FOP observation was given, but the model has no FOP (config.fop)")
            return ()
        if fop_obs is None:
            raise ObservationError(
                "the model has FOP (config.fop): pass fop_obs, the current observation as a FopObservation"
            )
        return self.fop.layer_adapters(fop_obs)

    def velocity(
        self,
        context: PrefixContext,
        state: Array | None,
        x_t: Array,
        time: Array,
        offset: Array | None = None,
        fop_obs: FopObservation | None = None,
        modulation: Modulation | None = None,
    ) -> Array:
        """One action-expert pass against a cached prefix: v_t [B, H, A] (openpi's clock).

        `state` [B, A] is read only for pi0's state token (pi0.5 may take None). `fop_obs`: the
        current observation (images [B, h, w, 3], state [B, A]); required with FOP, else None.
        `modulation`: pi0.5's adaRMS modulations of this pass, leading axes [B] or [B, H], already
        computed (`ravel_jax.rolling.ModulationTable`); they then stand for the conditioning of
        `time` and `offset` (time goes unread; offset must be None).
        """
        if modulation is not None:
            if not self.config.pi05:
                raise ValueError("a precomputed modulation needs pi0.5 (adaRMS); this is pi0")
            if offset is not None:
                raise ValueError("give the offset through the modulation, not both")
        tokens, suffix_mask, suffix_ar, cond = self.embed_suffix(state, x_t, time, offset)
        if modulation is not None:
            cond = None
        prefix_mask = context.prefix_mask
        batch, t = suffix_mask.shape
        prefix_part = jnp.broadcast_to(prefix_mask[:, None, :], (batch, t, prefix_mask.shape[1]))
        mask = jnp.concatenate([prefix_part, make_attn_mask(suffix_mask, suffix_ar)], axis=2)
        positions = (
            jnp.sum(prefix_mask, axis=-1, dtype=jnp.int32)[:, None]
            + jnp.cumsum(suffix_mask.astype(jnp.int32), axis=1)
            - 1
        )
        (_, suffix_out), _ = self.PaliGemma.llm(
            [None, tokens],
            positions,
            mask,
            conds=[None, cond],
            cache=context.kv_cache,
            modulations=[None, modulation],
            adapters=self.fop_adapters(fop_obs),
        )
        return self.action_out_proj(suffix_out[:, -x_t.shape[1] :])

    def velocity_joint(
        self,
        obs,
        x_t: Array,
        time: Array,
        offset: Array | None = None,
        *,
        remat: bool = False,
        fop_obs: FopObservation | None = None,
    ) -> Array:
        """v_t [B, H, A] from one joint prefix + suffix forward (the training path).

        `fop_obs` as in `velocity` (in training, the observation at t_a, not `obs` at t_o).
        """
        prefix_tokens, prefix_mask, prefix_ar = self.embed_prefix(obs)
        suffix_tokens, suffix_mask, suffix_ar, cond = self.embed_suffix(obs.state, x_t, time, offset)
        input_mask = jnp.concatenate([prefix_mask, suffix_mask], axis=1)
        ar_mask = jnp.concatenate([prefix_ar, suffix_ar], axis=0)
        mask = make_attn_mask(input_mask, ar_mask)
        positions = jnp.cumsum(input_mask.astype(jnp.int32), axis=1) - 1
        (_, suffix_out), _ = self.PaliGemma.llm(
            [prefix_tokens, suffix_tokens],
            positions,
            mask,
            conds=[None, cond],
            remat=remat,
            adapters=self.fop_adapters(fop_obs),
        )
        return self.action_out_proj(suffix_out[:, -x_t.shape[1] :])

    # -- openpi's entry points -----------------------------------------------------------------

    def compute_loss(self, rng: Array, obs, actions: Array, *, train: bool = False) -> Array:
        """openpi's flow-matching loss, [B, H]: mean over A of (v_t - (eps - a))^2.

        The rng is split three ways as openpi does (augmentation, noise, time); augmentation is
        the data pipeline's job here, so its key is unused.
        """
        del train
        _, noise_rng, time_rng = jax.random.split(rng, 3)
        noise = jax.random.normal(noise_rng, actions.shape)
        time = flow.sample_train_time(time_rng, actions.shape[:1])
        return self.loss_at(obs, actions, noise, time)

    def loss_at(self, obs, actions: Array, noise: Array, time: Array) -> Array:
        """The loss [B, H] for given noise [B, H, A] and time [B] or [B, H]."""
        x_t = flow.noisy_actions(actions, noise, time)
        v_t = self.velocity_joint(obs, x_t, time)
        return jnp.mean(jnp.square(v_t - flow.velocity_target(actions, noise)), axis=-1)

    def sample_actions(
        self, rng: Array, obs, *, num_steps: int = 10, noise: Array | None = None
    ) -> Array:
        """Full-chunk denoising: one prefill, then `num_steps` Euler steps (a scan).

        Returns clean actions [B, H, A] in normalised model space.
        """
        context = self.prefill(obs)
        batch = obs.tokenized_prompt.shape[0]
        shape = (batch, self.config.action_horizon, self.config.action_dim)
        if noise is None:
            noise = jax.random.normal(rng, shape)
        return self.denoise(context, obs.state, noise, num_steps=num_steps)

    def denoise(
        self, context: PrefixContext, state: Array | None, noise: Array, *, num_steps: int = 10
    ) -> Array:
        """Euler integration from `noise` [B, H, A] at t = 1 to t = 0 against a cached prefix.

        `state` [B, A] as in `velocity`. pi0.5 computes every step's adaRMS modulations up front
        in one batched GEMM per norm, so their 116.5 M weights (at full size) are read once per
        call rather than once per step.
        """
        dt = -1.0 / num_steps
        times = jnp.asarray(flow.euler_times(num_steps))
        batch = noise.shape[0]
        by_step = None
        if self.config.pi05:
            mods = self.expert_modulation(self.time_conditioning(times), self.PaliGemma.llm.dtype)
            # Each field [..., S, 3E] -> [S, ..., B, 3E]: the scan hands step s its rows, leading
            # axes [B].
            by_step = Modulation(
                *(
                    jnp.broadcast_to(
                        jnp.moveaxis(m, -2, 0)[..., None, :], (num_steps, *m.shape[:-2], batch, m.shape[-1])
                    )
                    for m in mods
                )
            )

        def step(x_t, per_step):
            t, modulation = per_step
            v_t = self.velocity(context, state, x_t, jnp.broadcast_to(t, (batch,)), modulation=modulation)
            return x_t + dt * v_t, None

        # The serving layout unrolls the steps as it does the layers: 3606 kernel launches per
        # full_denoise_chunk on an H100 against 4599 as a loop (benchmarks/count_kernels.py).
        x_0, _ = jax.lax.scan(step, noise, (times, by_step), unroll=self.PaliGemma.llm.unroll)
        return x_0


# -- building a model from a parameter tree -----------------------------------------------------


def abstract_model(config: Pi0Config) -> Pi0:
    """The model with shape-only parameters (no memory), for shapes and for loading into."""
    return nnx.eval_shape(lambda: config.create(nnx.Rngs(0)))


def param_shapes(config: Pi0Config) -> dict:
    """The model's parameter tree as a nested pure dict of `jax.ShapeDtypeStruct`."""
    return nnx.to_pure_dict(nnx.state(abstract_model(config), nnx.Param))


def model_params(model: Pi0) -> dict:
    """The model's parameters as openpi's nested pure dict of arrays."""
    return nnx.to_pure_dict(nnx.state(model, nnx.Param))


def model_from_params(config: Pi0Config, params: dict) -> Pi0:
    """Builds `Pi0` around an openpi-layout parameter tree, without copying the arrays.

    The tree must match the config path for path and shape for shape; otherwise
    CheckpointMismatchError names every offending path (CheckpointError for the other model kind).
    """
    from ravel_jax.checkpoints.openpi import check_params

    model = abstract_model(config)
    state = nnx.state(model, nnx.Param)
    check_params(params, nnx.to_pure_dict(state))
    nnx.replace_by_pure_dict(state, params)
    nnx.update(model, state)
    return model

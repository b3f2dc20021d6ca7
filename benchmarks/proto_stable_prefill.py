"""Prototype: the prefill with stable buffers (donated context, staged observation)."""
import statistics, time
import jax, jax.numpy as jnp, numpy as np
from bench_rolling import benchmark_model_config, random_observation, random_params
from flax import nnx
from ravel_jax.rolling import PREFILL_COMPILER_OPTIONS, RollingConfig, RollingPolicy

config = benchmark_model_config(horizon=10, text_tokens=200, small=False)
graphdef, params = random_params(config, seed=0)
policy = RollingPolicy(nnx.merge(graphdef, params), RollingConfig(10, 1), "serving", "pallas_layers")
obs = random_observation(config, 1)
frames = [jax.tree.map(lambda x: x.copy(), obs) for _ in range(4)]
opts = PREFILL_COMPILER_OPTIONS[policy.prefill_gemms]

def prefill(params, obs):
    return policy.merge(params).prefill(obs)

def prefill_into(params, obs, spare):
    del spare
    return policy.merge(params).prefill(obs)

plain = jax.jit(prefill, compiler_options=opts)
into = jax.jit(prefill_into, donate_argnums=2, keep_unused=True, compiler_options=opts)
stage = jax.jit(lambda staged, obs: jax.tree.map(lambda s, o: o + jnp.zeros_like(o), staged, obs), donate_argnums=0)
copy_out = jax.jit(lambda k: jax.tree.map(lambda x: x + jnp.zeros_like(x), k))

def run(name, step, n=40):
    walls = []
    held = None
    for i in range(n + 5):
        t = time.perf_counter()
        held_new = step(i)
        jax.block_until_ready(held_new)
        walls.append((time.perf_counter() - t) * 1e3)
        held = held_new  # the last context is kept through the next call
    w = walls[5:]
    s = sum(float(np.abs(np.asarray(l, np.float32)).sum()) for l in jax.tree.leaves(held))
    print(f"{name}: median {statistics.median(w):.3f} ms, P95 {np.percentile(w, 95):.3f}, sum {s:.6e}", flush=True)

run("plain held, same obs", lambda i: plain(policy.params, obs))
run("plain held, new frames", lambda i: plain(policy.params, frames[i % 4]))
box = {"k": plain(policy.params, obs)}
def donated(i, new_frames):
    box["k"] = into(policy.params, frames[i % 4] if new_frames else obs, box["k"])
    return copy_out(box["k"])
run("donated+copy, same obs", lambda i: donated(i, False))
run("donated+copy, new frames", lambda i: donated(i, True))
box["s"] = jax.tree.map(lambda x: x.copy(), obs)
def staged(i):
    box["s"] = stage(box["s"], frames[i % 4])
    box["k"] = into(policy.params, box["s"], box["k"])
    return copy_out(box["k"])
run("staged+donated+copy, new frames", staged)
before = [a.unsafe_buffer_pointer() for a in jax.tree.leaves(box["k"])]
box["k"] = into(policy.params, box["s"], box["k"])
print("aliasing:", [a.unsafe_buffer_pointer() == b for a, b in zip(jax.tree.leaves(box["k"]), before)])

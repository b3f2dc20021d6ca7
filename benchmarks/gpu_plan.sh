#!/usr/bin/env bash
# The GPU benchmarks of the open issues, in priority order, for one device lease of at most
# 600 s per command: part A is issue 3 (the only open issue): its latency table and the variants
# (GEMM backend for the prefill's memcpys, the Pallas decode attention; the step's xla and cuDNN
# profiles were taken on the H100 at 6b33c29); part B issue 7's runtime table (interleaved first)
# and the prefill's profile; part C issue 7's runtime with table modulation.
# Every step has its own time limit, so a lease cut short still returns the steps before it;
# each writes its log and table under OUT_DIR.
#
#   RAVEL_COMMIT=<hash> bash benchmarks/gpu_plan.sh OUT_DIR A|B|C|L|S
#
# L is part A cut to fit a lease of about 420 s (what is left after refused starts), S the
# prefill's GEMM-backend question alone for about 250 s.
#
# Run from the repository root (the device tool's copy of the working tree has no .git, so the
# commit comes in RAVEL_COMMIT). Tables go to OUT_DIR/*.md, in RESULTS.md's format.
set -o pipefail
out=$(realpath -m "${1:?usage: gpu_plan.sh OUT_DIR A|B|C|L|S}")
part=${2:?usage: gpu_plan.sh OUT_DIR A|B|C|L|S}
cd "$(dirname "$0")"
export PYTHONPATH=$PWD/..:$PWD TF_CPP_MIN_LOG_LEVEL=2 PYTHONUNBUFFERED=1
export RAVEL_COMMIT=${RAVEL_COMMIT:-unknown}
# One persistent XLA cache for every step and for part B after part A on the same warm machine:
# the steps compile the same pi0.5 functions, and a cache hit leaves their limits to the timing.
export JAX_COMPILATION_CACHE_DIR=/tmp/ravel_jax_xla_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
export JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=-1
mkdir -p "$out"

step() {  # step NAME SECONDS ARGS...: runs one benchmark, logs to OUT_DIR/NAME.log
    local name=$1 seconds=$2
    shift 2
    echo "== $name (limit ${seconds} s)"
    timeout "$seconds" python3 "$@" 2>&1 | grep -v "^W0\|^I0" | tee "$out/$name.log"
}

rows=rolling_step,rolling_step_table,encode_context,sync_rolling_10,sync_full_10
rows=$rows,first_action_rolling,first_action_full,siglip_x3,llm_prefill
case $part in
    A)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        # Cold, this step outran 150 s on the H100 (6b33c29); its rows now print as they finish.
        step rolling 240 bench_rolling.py --layout serving --rows "$rows" --repeats 200 \
            --prefill-repeats 20 --results "$out/rolling.md"
        # encode_context on the H100 (6b33c29): 61 memcpy kernels, 2.35 of its 12.1 ms of GPU time.
        # Most likely the GEMMs that autotuning hands from Triton to cuBLAS have their layer's slice
        # of the stacked weights copied out first (on a CPU compile for the H100, dynamic-slice
        # fusion only catches GEMMs that are cuBLAS before autotuning). no_fallback keeps every GEMM in Triton; cublas makes every GEMM
        # cuBLAS from the start. pallas: the decode-attention kernel in the step, never timed.
        step variants 330 rolling_variants.py --rows rolling_step,rolling_step_table,encode_context \
            --repeats 200 --prefill-repeats 20 --timeout 80 --variant base=serving \
            --variant no_fallback=serving:--xla_gpu_cublas_fallback=false \
            --variant cublas=serving:--xla_gpu_enable_triton_gemm=false \
            --variant pallas=serving/pallas --results "$out/variants.md"
        ;;
    B)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step runtime 310 bench_runtime.py --ticks 10000 --control-hz 100 --camera-hz 100 \
            --pieces 2 --threads-pieces 1 --results "$out/runtime.md"
        # SigLIP ran at about 63 TFLOP/s on the H200 (d356380): where do its 8.6 ms go?
        step profile_encode 50 profile_rolling.py --layout serving --function encode_context \
            --steps 5 --top 40 --results "$out/profile_encode.md"
        ;;
    C)  # issue 7's runtime with table modulation and three pieces of threads, after B
        step runtime_table 250 bench_runtime.py --ticks 10000 --control-hz 100 --camera-hz 100 \
            --pieces 2 --threads-pieces 3 --modulation table --results "$out/runtime_table.md"
        ;;
    L)  # part A cut to fit a lease of about 420 s: the goal rows, three variants
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step rolling 200 bench_rolling.py --layout serving \
            --rows rolling_step,encode_context,sync_full_10,first_action_rolling,siglip_x3,llm_prefill \
            --repeats 200 --prefill-repeats 20 --results "$out/rolling.md"
        step variants 200 rolling_variants.py --rows rolling_step,encode_context \
            --repeats 200 --prefill-repeats 20 --timeout 65 --variant base=serving \
            --variant no_fallback=serving:--xla_gpu_cublas_fallback=false \
            --variant cublas=serving:--xla_gpu_enable_triton_gemm=false --results "$out/variants.md"
        ;;
    S)  # the encode_context memcpy question alone, for a lease of about 250 s
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 230 rolling_variants.py --rows rolling_step,encode_context \
            --repeats 200 --prefill-repeats 20 --timeout 110 --variant base=serving \
            --variant no_fallback=serving:--xla_gpu_cublas_fallback=false --results "$out/variants.md"
        ;;
    *)
        echo "part must be A, B, C, L or S, got $part" >&2
        exit 2
        ;;
esac

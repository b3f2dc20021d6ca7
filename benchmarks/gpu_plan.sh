#!/usr/bin/env bash
# The GPU benchmarks of the open issues, in priority order, for one device lease of at most
# 600 s per command. Issue 3 (the only open issue): part A is its latency table with the
# prefill's default GEMMs (cuBLAS since 31e6ced's H200 run: encode_context 10.19 against 11.90
# ms; with the GeGLU kernel on Hopper since part V), the autotuned prefill as the baseline in the
# same run, the prefill's two parts under
# both GEMM backends, and the step with 1,024 keys (the rolling step's key count, 978, makes XLA
# pad the probabilities and v per layer on the compile-only H100; 1,024 does not). Part E, for
# a warm machine after A: the step under exhaustive Triton tiling search, and the profile of the
# cuBLAS prefill. Part F: the prefill against a baseline tree in the same lease, rows in turns and
# both profiles. Part G: the Pallas decode attention, alone and in the step against xla
# attention, and the pallas step's
# profile (the step rows only: about 350 s). Part H: the step with the Pallas layers against
# xla attention, the layers' products alone over tilings, and the Pallas layers' profile
# (about 450 s). Part I, after H: the goal rows under pallas_layers, with xla's as the
# baseline (about 550 s). Part J: split-K tilings of the Pallas layers in the step, their
# profiles and the goal rows under one (about 500 s). Part L: the normed products without their
# serial norm prologue against a baseline tree, two tilings, the profile with its host events
# and the goal rows under pallas_layers (about 560 s). Part M: the normed products' prologue
# loads issued together, against the baseline tree, with both profiles (about 300 s). Part N:
# command buffers that XLA does not re-record every call (about 330 s). Part O: the same with
# each call's outputs freed before the next, after the step under xla and pallas_layers (about
# 300 s). Part P: the step with programmatic dependent launch (on by default in jax 0.11.2) off,
# and a tiling with more splits (about 300 s).
# Part Q: the Pallas kernels releasing the next kernel as they start, against the default, twice
# each in turn, then both profiles (about 250 s). Part T: every goal row under pallas_layers, on
# one machine (about 300 s; parts R and S, since reverted, are in RESULTS.md). Part U: the host's
# dispatch of the step against calls with its argument leaves and with as many kernels, then the
# step's tails as started, with Python's garbage collector stopped, pinned, and polled in turns,
# then the goal rows with results blocked for and polled, in turns, and profiles of the polled
# step and prefill (about 600 s).
# Part X: the prefill with its outputs freed, kept, and kept with new observations, plain,
# without CUDA graphs, as RollingPolicy's two executables and through ContextEncoder, then the
# runtime's threads design against the interleaved one (about 270 s; part B is the full runtime
# table). Part Y: the adaRMS modulations
# made on the layer kernels' spare programs against a baseline tree, spare tile variants, both
# profiles, and XLA's own overlap of independent products (bench_streams; about 200 s). Part V:
# the LLM's gate/up product with its GeGLU as one Mosaic GPU kernel against cuBLAS and XLA's
# GeGLU: outputs compared (also a padded batch and float32 weights), rows in turns, the profile
# (about 450 s). Part D: the prefill's attention as one Mosaic GPU kernel against XLA's, rows in
# turns (about 330 s). Part PA: that kernel's tilings alone and in the prefill (about 550 s).
# Part AC: the goal rows with pi05_droid's masked camera left out of the prefix, against all three.
# Part GB: a grid-wide barrier's cost inside one Mosaic GPU kernel (`bench_grid_barrier.py`).
# Part CS: the step under each CUDA context scheduling flag (TF_CUDA_PLATFORM_GPU_DEVICE_SCHEDULE).
# Part PC: 18 chained decode products as one kernel each against one persistent kernel that
# streams their weights ahead of its grid barriers (`bench_persistent_chain.py`).
# Part GC: the GeGLU kernel's tilings (clusters of 2 sharing x tiles, MMAs left in flight),
# alone and in the prefill (about 550 s).
# Parts B and C are issue 7's runtime tables.
# Every step has its own time limit, so a lease cut short still returns the steps before it;
# each appends its log to OUT_DIR/log.txt and its table to a part's file under OUT_DIR (the
# device tool brings back 8 files at most: part P's per-step logs made 11, and its first table
# stayed behind).
#
#   RAVEL_COMMIT=<hash> bash benchmarks/gpu_plan.sh OUT_DIR A|AC|B|C|CS|D|E|F|G|GB|GC|H|I|J|K|L|M|N|O|P|PA|PC|Q|T|U|V|X|Y
#
# Run from the repository root (the device tool's copy of the working tree has no .git, so the
# commit comes in RAVEL_COMMIT). Tables go to OUT_DIR/*.md, in RESULTS.md's format.
set -o pipefail
out=$(realpath -m "${1:?usage: gpu_plan.sh OUT_DIR A|AC|B|C|CS|D|E|F|G|GB|GC|H|I|J|K|L|M|N|O|P|PA|PC|Q|T|U|V|X|Y}")
part=${2:?usage: gpu_plan.sh OUT_DIR A|AC|B|C|CS|D|E|F|G|GB|GC|H|I|J|K|L|M|N|O|P|PA|PC|Q|T|U|V|X|Y}
cd "$(dirname "$0")"
export PYTHONPATH=$PWD/..:$PWD TF_CPP_MIN_LOG_LEVEL=2 PYTHONUNBUFFERED=1
export RAVEL_COMMIT=${RAVEL_COMMIT:-unknown}
# One persistent XLA cache for every step and for part B after part A on the same warm machine:
# the steps compile the same pi0.5 functions, and a cache hit leaves their limits to the timing.
export JAX_COMPILATION_CACHE_DIR=/tmp/ravel_jax_xla_cache JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS=0
export JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES=-1
mkdir -p "$out"

step() {  # step NAME SECONDS ARGS...: runs one benchmark, its log appended to OUT_DIR/log.txt
    local name=$1 seconds=$2
    shift 2
    echo "== $name (limit ${seconds} s)" | tee -a "$out/log.txt"
    timeout "$seconds" python3 "$@" 2>&1 | grep -v "^W0\|^I0" | tee -a "$out/log.txt"
}

# The goal rows first: cold, at 31e6ced on an H200, the rows up to sync_rolling_10 took the
# whole 240 s (the setup and the chunks' compiles).
rows=rolling_step,encode_context,sync_full_10,first_action_rolling,first_action_full
rows=$rows,sync_rolling_10,rolling_step_table,siglip_x3,llm_prefill
case $part in
    A)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step rolling 300 bench_rolling.py --layout serving --rows "$rows" --repeats 200 \
            --prefill-repeats 20 --results "$out/rolling.md"
        step autotuned 120 bench_rolling.py --layout serving --prefill-gemms autotuned \
            --rows encode_context,sync_full_10 --prefill-repeats 20 --results "$out/autotuned.md"
        step keys1024 100 bench_rolling.py --layout serving --text-tokens 246 \
            --rows rolling_step,rolling_step_table --repeats 200 --label "246 text tokens, 1024 keys" \
            --results "$out/keys1024.md"
        # siglip_x3 and llm_prefill are plain jits: the first step timed them autotuned.
        XLA_FLAGS=--xla_gpu_enable_triton_gemm=false step parts_cublas 70 bench_rolling.py \
            --layout serving --rows siglip_x3,llm_prefill --prefill-repeats 20 \
            --label "cublas: --xla_gpu_enable_triton_gemm=false" --results "$out/parts_cublas.md"
        ;;
    E)  # after A on the same warm machine
        step variants 330 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 200 --prefill-repeats 20 --timeout 160 --variant base=serving \
            --variant exhaustive=serving:--xla_gpu_exhaustive_tiling_search=true \
            --results "$out/variants.md"
        step profile_encode 60 profile_rolling.py --layout serving --function encode_context \
            --steps 5 --top 30 --results "$out/profile_encode.md"
        ;;
    F)  # the prefill against a baseline tree, .bench_src/base (carried; ignored by git):
        #   git archive BASE ravel_jax benchmarks | tar -x -C .bench_src/base
        # and RAVEL_BASE_COMMIT=BASE; the two trees' rows in turns, two rounds, then both
        # profiles (about 420 s). The first step runs on a cold machine (CUDA's start and the
        # compiles without a cache): at 110 s it was cut off without a row on an H200 (ca7bf5e).
        : "${RAVEL_BASE_COMMIT:?set it to the commit of the baseline tree}"
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        for round in 1 2; do
            (cd ../.bench_src/base/benchmarks && PYTHONPATH=$PWD/..:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT \
                step prefill_base $((round==1?200:110)) bench_rolling.py --layout serving --attention pallas_layers \
                --prefill-repeats 30 --rows encode_context,siglip_x3,llm_prefill,sync_full_10 \
                --label "baseline tree, round $round" --results "$out/prefill.md"
            )
            step prefill 110 bench_rolling.py --layout serving --attention pallas_layers --prefill-repeats 30 \
                --rows encode_context,siglip_x3,llm_prefill,sync_full_10 --label "round $round" --results "$out/prefill.md"
        done
        (cd ../.bench_src/base/benchmarks && PYTHONPATH=$PWD/..:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT \
            step profile_base 80 profile_rolling.py --layout serving --attention pallas_layers \
            --function encode_context --drop-outputs --steps 10 --top 16 --results "$out/profiles.md"
        )
        step profile 80 profile_rolling.py --layout serving --attention pallas_layers --function encode_context \
            --drop-outputs --steps 10 --top 16 --results "$out/profiles.md"
        ;;
    G)  # the Pallas decode attention (split over keys, 228 launches a step against 318) alone,
        # then in the step against xla attention, each variant in its own process, then the
        # pallas step's profile
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step decode_attention 60 bench_decode_attention.py --repeats 500 --keys 64,128,256 \
            --results "$out/decode_attention.md"
        step variants 200 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 95 --variant xla=serving --variant pallas=serving/pallas \
            --results "$out/variants.md"
        step profile_pallas 90 profile_rolling.py --layout serving --attention pallas --steps 10 \
            --top 20 --results "$out/profile_pallas.md"
        ;;
    H)  # the Pallas layers (six kernels a layer; 138 launches a step against 318): the step
        # under xla and pallas_layers, each in its own process, the four products alone over
        # tilings and both weight layouts, then the pallas_layers step's profile
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 195 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 95 --variant xla=serving \
            --variant pallas_layers=serving/pallas_layers --results "$out/variants.md"
        step decode_gemms 170 bench_decode_gemms.py --repeats 200 \
            --blocks 16x256,32x256,64x256,32x512,16x512s4,16x256t,32x256t,64x256t,32x512ts4 \
            --results "$out/decode_gemms.md"
        step profile_pallas_layers 80 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 10 --top 20 --results "$out/profile_pallas_layers.md"
        ;;
    I)  # after H, where pallas_layers won the step: the goal rows under pallas_layers, then the
        # rows that hold Euler or rolling steps under xla attention as their baseline (the
        # prefill's executable is the same under both, so the second step finds it in the cache)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step rolling_pallas_layers 300 bench_rolling.py --layout serving --attention pallas_layers \
            --rows "$rows" --repeats 200 --prefill-repeats 20 --results "$out/rolling_pallas_layers.md"
        step rolling_xla 250 bench_rolling.py --layout serving \
            --rows rolling_step,sync_full_10,first_action_rolling,first_action_full,sync_rolling_10,rolling_step_table \
            --repeats 200 --prefill-repeats 20 --results "$out/rolling_xla.md"
        ;;
    J)  # split-K for the Pallas layers' products, after H (the 32- and 40-program products ran at
        # a quarter of the 128-program one's bandwidth) and the join that loads every key block
        # at once: the step under xla and pallas_layers, then pallas_layers under five tilings
        # (programs per product: qkv, out, gate_up, down), each in its own process, the
        # profiles of the default and of tiling A, then the goal rows under tiling A
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 150 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 70 --variant xla=serving \
            --variant pallas_layers=serving/pallas_layers --results "$out/variants.md"
        tilings_A=qkv=32x256k4,out=32x256k4,gate_up=32x256k2,down=32x256k8  # 160 128 256 256
        tilings_B=qkv=16x256k2,out=16x256k4,gate_up=32x256k2,down=16x256k8  # 160 256 256 512
        tilings_C=qkv=32x256k2,out=32x256k2,gate_up=32x256,down=32x256k4  # 80 64 128 128
        tilings_D=qkv=32x128k4,out=32x128k8,gate_up=32x128k4,down=32x128k16  # 160 256 512 512
        tilings_E=qkv=32x256k4,out=32x256k8,gate_up=64x256k4,down=32x256k16  # 160 256 256 512
        for t in A B C D E; do
            tilings=tilings_$t
            step "tilings_$t" 55 bench_rolling.py --layout serving --attention pallas_layers \
                --layer-tilings "${!tilings}" --rows rolling_step,rolling_step_table --repeats 300 \
                --prefill-repeats 5 --label "tiling $t" --results "$out/tilings.md"
        done
        step profile_default 45 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 10 --top 20 --results "$out/profiles.md"
        step profile_A 45 profile_rolling.py --layout serving --attention pallas_layers \
            --layer-tilings "$tilings_A" --steps 10 --top 20 --results "$out/profiles.md"
        step goal_A 150 bench_rolling.py --layout serving --attention pallas_layers \
            --layer-tilings "$tilings_A" --rows rolling_step,encode_context,sync_full_10,first_action_rolling,sync_rolling_10 \
            --repeats 200 --prefill-repeats 20 --results "$out/goal_A.md"
        ;;
    K)  # the launch side of the Pallas layers' step (tiling C, the default since J): on the H200
        # its GPU work was 0.88 ms of a 1.87 ms step. The step under xla and pallas_layers with
        # command buffers as they are, off, and with every type and graphs of any size; then
        # the pallas_layers profile with graphs of any size
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 330 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 60 --variant xla=serving \
            --variant pallas_layers=serving/pallas_layers \
            --variant pallas_layers_no_graphs=serving/pallas_layers:--xla_gpu_enable_command_buffer= \
            --variant "pallas_layers_graphs=serving/pallas_layers:--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION --xla_gpu_graph_min_graph_size=1" \
            --variant "xla_graphs=serving:--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION --xla_gpu_graph_min_graph_size=1" \
            --results "$out/variants.md"
        XLA_FLAGS="--xla_gpu_enable_command_buffer=FUSION,CUBLAS,CUBLASLT,CUSTOM_CALL,CUDNN,DYNAMIC_SLICE_FUSION --xla_gpu_graph_min_graph_size=1" \
            step profile_graphs 45 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 10 --top 12 --results "$out/profile_graphs.md"
        ;;
    L)  # the normed products accumulate x (1 + scale) @ W, shift @ W and the squares in their
        # main loop (no serial norm prologue), the residual products load their epilogue's
        # operands first: the step against the baseline tree .bench_src/base (as part F; its
        # commit in RAVEL_BASE_COMMIT) and xla, each in its own process; then two tilings the
        # prologue's removal may change (GeGLU split, q/k/v unsplit), the profile with the
        # host's events, and the goal rows
        : "${RAVEL_BASE_COMMIT:?set it to the commit of the baseline tree}"
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        (cd ../.bench_src/base/benchmarks && PYTHONPATH=$PWD/..:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT \
            step base 120 bench_rolling.py --layout serving --attention pallas_layers \
            --rows rolling_step,rolling_step_table --repeats 300 --label "baseline tree" \
            --results "$out/steps.md"
        )
        step pallas_layers 70 bench_rolling.py --layout serving --attention pallas_layers \
            --rows rolling_step,rolling_step_table --repeats 300 --results "$out/steps.md"
        step xla 70 bench_rolling.py --layout serving --rows rolling_step,rolling_step_table \
            --repeats 300 --results "$out/steps.md"
        tilings_F=qkv=32x256k2,out=32x256k2,gate_up=32x256k2,down=32x256k4  # 80 64 256 128
        tilings_G=qkv=32x256,out=32x256k2,gate_up=32x256,down=32x256k4  # 40 64 128 128
        for t in F G; do
            tilings=tilings_$t
            step "tilings_$t" 55 bench_rolling.py --layout serving --attention pallas_layers \
                --layer-tilings "${!tilings}" --rows rolling_step,rolling_step_table --repeats 300 \
                --label "tiling $t" --results "$out/steps.md"
        done
        step profile 50 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 20 --results "$out/profile.md"
        step goal 140 bench_rolling.py --layout serving --attention pallas_layers \
            --rows rolling_step,encode_context,sync_full_10,first_action_rolling,sync_rolling_10 \
            --repeats 200 --prefill-repeats 20 --results "$out/goal.md"
        ;;
    M)  # after L, whose main-loop norm made the step 1.12x slower than its baseline: the
        # baseline's norm with its prologue's loads issued together, the residual products'
        # epilogue operands loaded first. The step against the baseline tree .bench_src/base
        # (its commit in RAVEL_BASE_COMMIT), then both profiles (the baseline's with this tree's
        # profile_rolling.py), each in its own process
        : "${RAVEL_BASE_COMMIT:?set it to the commit of the baseline tree}"
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        base=$(realpath ../.bench_src/base)
        PYTHONPATH=$base:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT step base 120 bench_rolling.py \
            --layout serving --attention pallas_layers --rows rolling_step,rolling_step_table \
            --repeats 300 --label "baseline tree" --results "$out/steps.md"
        step pallas_layers 80 bench_rolling.py --layout serving --attention pallas_layers \
            --rows rolling_step,rolling_step_table --repeats 300 --results "$out/steps.md"
        PYTHONPATH=$base:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT step profile_base 50 profile_rolling.py \
            --layout serving --attention pallas_layers --steps 20 --top 16 --results "$out/profiles.md"
        step profile 50 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 16 --results "$out/profiles.md"
        ;;
    N)  # after M: the GPU ran the step's 139 kernels without a gap (5 us idle in a 0.83 ms
        # span) but started 0.3 ms after the call, the host re-recording the command buffer
        # (command_buffer::update) and re-uploading it (cuGraphLaunch) every call, since some
        # buffer's address changed. XLA's VA remapping keeps the addresses the graph holds:
        # the step under both update modes that use it, each in its own process, then the
        # profiles with and without, whose output sums must agree
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 250 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 60 --variant pallas_layers=serving/pallas_layers \
            --variant skip_temp=serving/pallas_layers:--xla_gpu_command_buffer_update_mode=SKIP_TEMP \
            --variant skip_profiled=serving/pallas_layers:--xla_gpu_command_buffer_update_mode=SKIP_PROFILED \
            --variant xla_skip_profiled=serving:--xla_gpu_command_buffer_update_mode=SKIP_PROFILED \
            --results "$out/variants.md"
        step profile 40 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 12 --results "$out/profiles.md"
        XLA_FLAGS=--xla_gpu_command_buffer_update_mode=SKIP_PROFILED step profile_skip_profiled 40 \
            profile_rolling.py --layout serving --attention pallas_layers --steps 20 --top 12 \
            --results "$out/profiles.md"
        ;;
    O)  # after N, where VA remapping left command_buffer::update in every call and made the
        # step 1.07-1.10x slower: is it the outputs that move? Their buffer is allocated while
        # the last call's is still held, so its address alternates. The profile with each
        # call's outputs freed before the next, with and without SKIP_TEMP (the temp buffer's
        # address kept), then as before, held; first the step under pallas_layers and xla, each
        # in its own process (pallas_layers first: on a fresh machine xla's first process
        # overran 60 s with its cold compiles)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 150 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 70 --variant pallas_layers=serving/pallas_layers \
            --variant xla=serving --results "$out/variants.md"
        step profile_drop 40 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 12 --drop-outputs --results "$out/profiles.md"
        XLA_FLAGS=--xla_gpu_command_buffer_update_mode=SKIP_TEMP step profile_drop_skip_temp 40 \
            profile_rolling.py --layout serving --attention pallas_layers --steps 20 --top 12 \
            --drop-outputs --results "$out/profiles.md"
        step profile_hold 40 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 12 --results "$out/profiles.md"
        ;;
    P)  # after O: jax 0.11.2 turns PDL on by default (xla_gpu_enable_pdl, _launch), which
        # lets a kernel start while the one before it finishes where the kernel waits on the
        # grid before it (griddepcontrol.wait) before reading what that grid wrote. Does XLA
        # launch the Pallas kernels so? The step under pallas_layers with PDL on and off, each in
        # its own process; the profiles with outputs freed, whose sums must agree; then a tiling
        # with twice LAYER_TILINGS' splits. Which kernels wait and which release the next is read
        # off the PTX without a GPU: count_kernels.py --grid-dependency
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step variants 150 rolling_variants.py --rows rolling_step,rolling_step_table \
            --repeats 300 --timeout 70 --variant pallas_layers=serving/pallas_layers \
            --variant "pallas_layers_pdl_off=serving/pallas_layers:--xla_gpu_enable_pdl=false --xla_gpu_enable_pdl_launch=false" \
            --results "$out/variants.md"
        step profile 40 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 12 --drop-outputs --results "$out/profiles.md"
        XLA_FLAGS="--xla_gpu_enable_pdl=false --xla_gpu_enable_pdl_launch=false" \
            step profile_pdl_off 40 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 12 --drop-outputs --results "$out/profiles.md"
        # split-K doubled: 160, 128, 256 and 256 programs
        step tilings_H 55 bench_rolling.py --layout serving --attention pallas_layers \
            --layer-tilings qkv=32x256k4,out=32x256k4,gate_up=32x256k2,down=32x256k8 \
            --rows rolling_step,rolling_step_table --repeats 300 --label "tiling H" --results "$out/steps.md"
        ;;
    Q)  # after P: XLA begins every kernel with griddepcontrol.wait, and its GEMM fusions let
        # the next kernel launch early (launch_dependents); the Pallas kernels did not. With
        # --early-release (grid_dependency.EARLY_RELEASE) each of their programs executes it
        # right after the wait. The step without and with it, alternately, each in its own
        # process, then the profiles with outputs freed, whose sums must agree
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        for round in 1 2; do
            step "default_$round" 60 bench_rolling.py --layout serving --attention pallas_layers \
                --rows rolling_step,rolling_step_table --repeats 300 --label "round $round" \
                --results "$out/steps.md"
            step "early_release_$round" 60 bench_rolling.py --layout serving --attention pallas_layers \
                --early-release --rows rolling_step,rolling_step_table --repeats 300 --label "round $round" \
                --results "$out/steps.md"
        done
        step profile 40 profile_rolling.py --layout serving --attention pallas_layers \
            --steps 20 --top 12 --drop-outputs --results "$out/profiles.md"
        step profile_early_release 40 profile_rolling.py --layout serving --attention pallas_layers \
            --early-release --steps 20 --top 12 --drop-outputs --results "$out/profiles.md"
        ;;
    T)  # the goal rows under pallas_layers on one machine, the full-denoising chunk the
        # baseline of the ratio column (the prefill runs xla attention under both); results
        # polled ready, as the action loop and Policy.infer wait for them (since 74c031e; the
        # runs of this part before ef94913 blocked)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step goal 400 bench_rolling.py --layout serving --attention pallas_layers --wait poll --rows "$rows" \
            --repeats 200 --prefill-repeats 20 --results "$out/goal.md"
        ;;
    X)  # a kept context made XLA re-record the prefill's CUDA graphs every call (3925737's
        # profile); ContextEncoder encodes into buffers of its own and hands out a copy, and
        # since c9774d6 encode_context runs as two executables (--stages; H200 only so far)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step prefill_graphs 200 bench_prefill_graphs.py --calls 40 --rounds 2 --variant graphs= \
            --variant no_graphs=xla_gpu_enable_command_buffer= --stages --encoder --results "$out/prefill_graphs.md"
        step runtime 170 bench_runtime.py --ticks 2000 --warmup 200 --pieces 2 --threads-pieces 1 \
            --results "$out/runtime.md"
        ;;
    Y)  # the adaRMS modulations made by the layer kernels' spare programs (spare_products),
        # against the baseline tree .bench_src/base (its commit in RAVEL_BASE_COMMIT; run with
        # its own scripts, which may predate this tree's flags) in two rounds of turns; three
        # other spare tiles; both profiles with outputs freed; and whether XLA would overlap the
        # modulation products with the layers itself, on streams or in a CONCURRENT command
        # buffer (bench_streams; about 200 s)
        : "${RAVEL_BASE_COMMIT:?set it to the commit of the baseline tree}"
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        for round in 1 2; do
            (cd ../.bench_src/base/benchmarks && PYTHONPATH=$PWD/..:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT \
                step base 120 bench_rolling.py --layout serving --attention pallas_layers \
                --rows rolling_step,rolling_step_table --repeats 300 --label "baseline tree, round $round" \
                --results "$out/steps.md"
            )
            step spare 80 bench_rolling.py --layout serving --attention pallas_layers \
                --rows rolling_step,rolling_step_table --repeats 300 --label "round $round" --results "$out/steps.md"
        done
        for tiles in 32x256 128x256 64x512; do
            step spare_tiles 80 bench_rolling.py --layout serving --attention pallas_layers --rows rolling_step \
                --repeats 300 --spare-tiles $tiles --results "$out/tiles.md"
        done
        (cd ../.bench_src/base/benchmarks && PYTHONPATH=$PWD/..:$PWD RAVEL_COMMIT=$RAVEL_BASE_COMMIT \
            step profile_base 60 profile_rolling.py --layout serving --attention pallas_layers --steps 50 \
            --top 14 --drop-outputs --results "$out/profiles.md"
        )
        step profile 60 profile_rolling.py --layout serving --attention pallas_layers --steps 50 --top 14 \
            --drop-outputs --results "$out/profiles.md"
        step streams 100 bench_streams.py --results "$out/streams.md"
        ;;
    V)  # the LLM's gate/up product with its GeGLU as one Mosaic GPU kernel (prefill_gemms
        # cublas_geglu; 0.85x cuBLAS and XLA's GeGLU alone on an H100) against cublas: the
        # outputs compared (batch 1, a padded batch of 2, float32 weights), the rows in turns
        # over two rounds, then the kernel's profile (about 450 s)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step compare 200 compare_prefill.py --layout serving --attention pallas_layers \
            --prefill-gemms cublas,cublas_geglu --results "$out/compare.md"
        step compare_batch 150 compare_prefill.py --layout serving --attention pallas_layers \
            --prefill-gemms cublas,cublas_geglu --batch 2 --results "$out/compare.md"
        step compare_f32 150 compare_prefill.py --layout serving --attention pallas_layers \
            --prefill-gemms cublas,cublas_geglu --param-dtype float32 --results "$out/compare.md"
        for round in 1 2; do
            step cublas 110 bench_rolling.py --layout serving --attention pallas_layers --prefill-gemms cublas \
                --prefill-repeats 30 --rows encode_context,sync_full_10 --label "round $round" --results "$out/geglu.md"
            step geglu 110 bench_rolling.py --layout serving --attention pallas_layers --prefill-gemms cublas_geglu \
                --prefill-repeats 30 --rows encode_context,sync_full_10 --label "round $round" --results "$out/geglu.md"
        done
        step profile 80 profile_rolling.py --layout serving --attention pallas_layers --prefill-gemms cublas_geglu \
            --function encode_context --drop-outputs --steps 10 --top 16 --results "$out/profile.md"
        ;;
    D)  # the prefill's attention as one Mosaic GPU kernel (prefill_attention mosaic; a one-off
        # script's two leases gave encode_context 0.99x, this part's at b8fe92b 1.00x) against
        # XLA's einsums: the rows in turns over two rounds (about 330 s; cold, the first step's
        # compiles took its whole limit there)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        for round in 1 2; do
            for attention in xla mosaic; do
                step "$attention" 110 bench_rolling.py --layout serving --attention pallas_layers \
                    --prefill-attention "$attention" --prefill-repeats 30 --rows encode_context,sync_full_10 \
                    --label "round $round" --results "$out/attention.md"
            done
        done
        ;;
    PA)  # the prefill's attention kernel over tilings: 3 stages fit since the key validity comes
        # from global memory (2 stages left each step about one step's time to land its keys and
        # values). The kernel alone against XLA's einsums, then encode_context and prefill + 10
        # steps under xla and two tilings, in turns over two rounds (about 450 s; cold, the first
        # prefill step compiles without a cache, so it has 200 s: part D's 110 s cut it off; at
        # 18d4af1 on an H200 the kernel step's 100 s ended after its first three variants)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step kernel 170 bench_prefix_attention.py --tilings 64x2,64x3,64x2w2,64x3u --repeats 200 \
            --results "$out/kernel.md"
        for round in 1 2; do
            step xla $((round==1?200:110)) bench_rolling.py --layout serving --attention pallas_layers \
                --prefill-attention xla --prefill-repeats 30 --rows encode_context,sync_full_10 \
                --label "round $round" --results "$out/attention.md"
            for tiling in 64x2 64x3; do
                step "mosaic_$tiling" 110 bench_rolling.py --layout serving --attention pallas_layers \
                    --prefill-attention mosaic --prefix-tiling "$tiling" --prefill-repeats 30 \
                    --rows encode_context,sync_full_10 --label "round $round" --results "$out/attention.md"
            done
        done
        ;;
    AC)  # pi05_droid's deployment: its right wrist camera always masked, so left out of the
        # prefix (load_policy(absent_cameras=...); 712 prefix tokens against 968, SigLIP over 2
        # cameras), against all 3, in turns over two rounds, results polled (about 250 s)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        limit=150
        for round in 1 2; do
            for absent in "" right_wrist_0_rgb; do
                step "cameras_${absent:-all}" $limit bench_rolling.py --layout serving --attention pallas_layers \
                    --wait poll --absent-cameras "$absent" --prefill-repeats 30 --repeats 300 \
                    --rows rolling_step,encode_context,first_action_rolling,sync_full_10 \
                    --label "round $round" --results "$out/cameras.md"
                limit=90
            done
        done
        ;;
    GB)  # what a grid-wide barrier costs in one Mosaic GPU kernel of one program per SM, before a
        # persistent decode layer (about 5 barriers a layer, 90 a step) is written (about 60 s)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step barrier 100 bench_grid_barrier.py --barriers 0,1,10,100,1000 --results "$out/barrier.md"
        ;;
    CS)  # the CUDA context's scheduling flag (XLA reads TF_CUDA_PLATFORM_GPU_DEVICE_SCHEDULE:
        # spin, yield or blocking_sync; unset, auto, which spins with one context on 16 cores). A
        # result is marked ready by a host function that the driver's own thread runs after the
        # last kernel (README, "after the last kernel"): does the flag change how soon? The step
        # rows under each flag in turns over two rounds, polled (about 300 s)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        limit=150
        for round in 1 2; do
            step schedule_auto $limit bench_rolling.py --layout serving --attention pallas_layers --wait poll \
                --repeats 300 --rows rolling_step,rolling_step_table --label "auto, round $round" \
                --results "$out/schedule.md"
            limit=90
            for flag in spin blocking_sync; do
                TF_CUDA_PLATFORM_GPU_DEVICE_SCHEDULE=$flag step "schedule_$flag" 90 bench_rolling.py --layout serving \
                    --attention pallas_layers --wait poll --repeats 300 --rows rolling_step,rolling_step_table \
                    --label "$flag, round $round" --results "$out/schedule.md"
            done
        done
        ;;
    PC)  # chained decode products (the MLP's first, 16 MB a layer, 18 layers): XLA's dots, one
        # swap-AB Mosaic kernel a product, and one persistent kernel for the chain whose weight
        # loads run ahead of its grid barriers (issued by its one warpgroup, or streamed by a
        # warpgroup of their own), over two tilings (about 150 s)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step chain 200 bench_persistent_chain.py --tilings 256x4,128x6 --repeats 300 --results "$out/chain.md"
        ;;
    GC)  # the GeGLU kernel's tilings: at 6da572d and e80f002 clusters of 2 sharing x tiles by
        # TMA multicast were 1.01x-1.03x its time (L2 is not its limit). Next, each compute
        # warpgroup leaving one MMA in flight as it issues the next step's (d1; d0 waits for every
        # step's). The kernel alone against cuBLAS and XLA's GeGLU over tilings, then
        # encode_context and prefill + 10 steps under d0 and d1 in turns over two rounds (about
        # 550 s; the first, cold step has 200 s)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step kernel 150 bench_geglu_gemm.py --tilings 64x64x4,64x64x4d1,64x64x3d1,64x64x4c2d1 \
            --repeats 100 --results "$out/kernel.md"
        limit=200
        for round in 1 2; do
            for tiling in 64x64x4 64x64x4d1; do
                step "geglu_$tiling" $limit bench_rolling.py --layout serving --attention pallas_layers \
                    --prefill-gemms cublas_geglu --geglu-tiling "$tiling" --prefill-repeats 30 \
                    --rows encode_context,sync_full_10 --label "round $round" --results "$out/geglu.md"
                limit=110
            done
        done
        ;;
    U)  # the step's dispatch (0.11 to 0.46 ms on the H100s so far): its 58 argument leaves, or
        # the 139 kernels of its CUDA graph? And how much of its P95 is the host's, and how much
        # does polling the result ready beat sleeping in block_until_ready? (At 74c031e on an
        # H100, in turns: the step 0.80x-0.83x, its next dispatch 0.12 against 0.31 ms.) Then the
        # goal rows waited for either way, in turns, and profiles of the polled calls.
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step dispatch 150 bench_dispatch.py --attention pallas_layers --chains 1,35,139 --repeats 300 \
            --results "$out/dispatch.md"
        limit=150
        for round in 1 2; do
            for wait in block poll; do
                step "wait_$wait" $limit bench_rolling.py --layout serving --attention pallas_layers --wait "$wait" \
                    --rows rolling_step,rolling_step_table,encode_context,first_action_rolling,sync_full_10 \
                    --prefill-repeats 30 --repeats 300 --label "round $round" --results "$out/wait.md"
                limit=90
            done
        done
        # Where the polled step's and prefill's walls go beyond the GPU's span (about 90 s)
        for function in rolling_step encode_context; do
            step "profile_${function}_poll" 60 profile_rolling.py --layout serving --attention pallas_layers \
                --function "$function" --drop-outputs --steps 20 --wait poll --results "$out/profile.md"
        done
        ;;
    B)
        nvidia-smi --query-gpu=name,memory.total --format=csv | tee "$out/card.txt"
        step runtime 310 bench_runtime.py --ticks 10000 --control-hz 100 --camera-hz 100 \
            --pieces 2 --threads-pieces 1 --results "$out/runtime.md"
        ;;
    C)  # issue 7's runtime with table modulation and three pieces of threads, after B
        step runtime_table 250 bench_runtime.py --ticks 10000 --control-hz 100 --camera-hz 100 \
            --pieces 2 --threads-pieces 3 --modulation table --results "$out/runtime_table.md"
        ;;
    *)
        echo "part must be A, AC, B, C, D, E, F, G, GB, GC, H, I, J, K, L, M, N, O, P, PA, Q, T, U, V, X or Y, got $part" >&2
        exit 2
        ;;
esac

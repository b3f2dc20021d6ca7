"""benchmarks/count_kernels.py reads kernel launches off optimised HLO text as XLA's GPU
compiler writes it (the compile itself needs jax's CUDA plugin, which CI does not install)."""

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from count_kernels import count_launches, grid_dependency_instructions, opcode_of, parse_computations  # noqa: E402

# A scan of 3 steps as XLA's GPU compiler emits it for an H100 (trimmed): a GEMM fusion and two
# loop fusions per step, a compare fusion as the loop condition, a reduction after the loop.
HLO = """\
HloModule jit_f, is_scheduled=true

%region_0.1 (arg_tuple.1: (s32[], f32[64,256], f32[256,256])) -> (s32[], f32[64,256], f32[256,256]) {
  %arg_tuple.1 = (s32[], f32[64,256]{1,0}, f32[256,256]{1,0}) parameter(0)
  %get-tuple-element.6 = s32[] get-tuple-element(%arg_tuple.1), index=0
  %loop_add_fusion.1 = s32[] fusion(%get-tuple-element.6), kind=kLoop, calls=%fused_add.1
  %bitcast.2 = f32[8,32,256]{2,1,0} bitcast(%get-tuple-element.6)
  %gemm_fusion_dot = f32[8,64,256]{2,1,0} fusion(%bitcast.2, %bitcast.2), kind=kCustom, calls=%gemm_fusion_dot_computation
  %loop_add_fusion = f32[64,256]{1,0} fusion(%gemm_fusion_dot), kind=kLoop, calls=%fused_add
  ROOT %tuple.2 = (s32[], f32[64,256]{1,0}, f32[256,256]{1,0}) tuple(%loop_add_fusion.1, %loop_add_fusion, %bitcast.2)
}

%region_1.2 (arg_tuple.3: (s32[], f32[64,256], f32[256,256])) -> pred[] {
  %arg_tuple.3 = (s32[], f32[64,256]{1,0}, f32[256,256]{1,0}) parameter(0)
  ROOT %loop_compare_fusion = pred[] fusion(%arg_tuple.3), kind=kLoop, calls=%fused_compare
}

ENTRY %main.4 (x.1: f32[64,256], w.1: f32[256,256]) -> f32[256] {
  %x.1 = f32[64,256]{1,0} parameter(0)
  %w.1 = f32[256,256]{1,0} parameter(1)
  %copy = f32[64,256]{1,0} copy(%x.1)
  %cublas = (f32[64,256]{1,0}, s8[4194304]{0}) custom-call(%copy, %w.1), custom_call_target="__cublas$gemm"
  %tuple = (s32[], f32[64,256]{1,0}, f32[256,256]{1,0}) tuple(%copy, %copy, %w.1)
  %while.5 = (s32[], f32[64,256]{1,0}, f32[256,256]{1,0}) while(%tuple), condition=%region_1.2, body=%region_0.1, backend_config={"known_trip_count":{"n":"3"},"known_init_step":{"init":"0","step":"1"}}
  %while.7.0 = f32[64,256]{1,0} get-tuple-element(%while.5), index=1
  ROOT %input_reduce_fusion = f32[256]{0} fusion(%while.7.0), kind=kInput, calls=%fused_reduce
}
"""


def test_counts_every_launch_of_a_loop_per_iteration():
    computations, entry = parse_computations(HLO)
    assert entry == "main.4"
    counts = count_launches(computations, entry)
    # entry: copy, cuBLAS, reduce; 3 iterations of (GEMM fusion, 2 loop fusions, condition).
    assert counts == {"copy": 1, "gemm": 1 + 3, "fusion": 1 + 3 * 3}


def test_reads_the_opcode_after_a_tuple_shape():
    line = '  %c = (f32[2]{0}, s8[4]{0}) custom-call(%a), custom_call_target="__cudnn$fmhaScaleBiasSoftmax"'
    assert opcode_of(line) == "custom-call"
    computations, entry = parse_computations(f"ENTRY %e (a: f32[2]) -> f32[2] {{\n{line}\n}}\n")
    assert count_launches(computations, entry) == {"attention": 1}
    conv = line.replace("__cudnn$fmhaScaleBiasSoftmax", "__cudnn$convBiasActivationForward")
    computations, entry = parse_computations(f"ENTRY %e (a: f32[2]) -> f32[2] {{\n{conv}\n}}\n")
    assert count_launches(computations, entry) == {"conv": 1}


def test_a_cublas_call_in_a_dynamic_slice_fusion_is_a_gemm():
    line = (
        "  %dynamic_slice_fusion = (bf16[768,3456]{1,0}, s8[33554432]{0}) fusion(%w, %x), "
        "kind=kCustom, calls=%dynamic-slice-fusion"
    )
    computations, entry = parse_computations(f"ENTRY %e (w: bf16[2]) -> bf16[2] {{\n{line}\n}}\n")
    assert count_launches(computations, entry) == {"gemm": 1}


def test_a_loop_of_unknown_length_is_an_error_not_a_guess():
    hlo = HLO.replace(',"known_trip_count":{"n":"3"}', "").replace('{"known_trip_count":{"n":"3"},', "{")
    with pytest.raises(ValueError, match="while loop without a known trip count"):
        count_launches(*parse_computations(hlo))


def test_reads_each_kernels_grid_dependency_instructions_off_its_ptx():
    # Trimmed from the PTX XLA compiles for an H100: a fusion that waits and releases, a Pallas
    # kernel that only waits, a kernel with neither.
    ptx = """\
.visible .entry gemm_fusion_dot_7(
	.param .u64 .ptr .align 16 gemm_fusion_dot_7_param_0
)
{
	griddepcontrol.wait;
	ld.global.b32 { %r1 }, [ %rd1 + 0 ];
	griddepcontrol.launch_dependents;
	ret;
}
.visible .entry norm_geglu(
	.param .u64 .ptr .align 256 norm_geglu_param_0
)
{
	griddepcontrol.wait;
	ret;
}
.entry copy_kernel$1(
)
{
	ret;
}
"""
    assert grid_dependency_instructions(ptx) == {
        "gemm_fusion_dot_7": (1, 1), "norm_geglu": (1, 0), "copy_kernel$1": (0, 0),
    }

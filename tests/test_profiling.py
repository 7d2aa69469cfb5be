"""dem_jax.bench.profiling: HLO metadata lookup, layer folding and the per-part device-time table."""
import pytest

from dem_jax.bench.profiling import fold, op_names, summarise

HLO = """HloModule jit__act_impl

%fused_computation.7 (p0: bf16[512,512]) -> bf16[512,2048] {
  %p0 = bf16[512,512]{1,0} parameter(0)
  %gelu = bf16[512,2048]{1,0} erf(%p0), metadata={op_name="jit(_act_impl)/ConvNeXt/stages_2/layers_11/gelu/erf" source_file="x.py"}
}

ENTRY %main.9 (Arg_0: bf16[512,512]) -> bf16[512,2048] {
  %Arg_0 = bf16[512,512]{1,0} parameter(0)
  %fusion.7 = bf16[512,2048]{1,0} fusion(%Arg_0), kind=kLoop, calls=%fused_computation.7
  %dot.3 = bf16[16,768]{1,0} dot(%Arg_0, %Arg_0), metadata={op_name="jit(_act_impl)/TokenTransformer/blocks/3/cross/q/dot_general"}
  ROOT %copy.1 = bf16[16,768]{1,0} copy(%dot.3)
}
"""


def test_op_names_reads_metadata_and_fusion_bodies():
    names = op_names(HLO)
    assert names["dot.3"].endswith("blocks/3/cross/q/dot_general")
    assert names["fusion.7"].endswith("stages_2/layers_11/gelu/erf")  # from the called computation
    assert "copy.1" not in names  # no metadata anywhere


def test_fold_merges_layers():
    assert fold("jit(_act_impl)/ConvNeXt/stages_2/layers_11/gelu/erf") == "ConvNeXt/stages_2/layers_*/gelu/erf"
    assert fold("jit(f)/TokenTransformer/blocks/3/cross/q/dot_general", depth=4) == "TokenTransformer/blocks/*/cross"


def test_summarise_per_call_and_unknown_ops():
    ev = [{"name": "k1", "dur": 10.0, "args": {"hlo_op": "fusion.7"}},
          {"name": "k2", "dur": 30.0, "args": {"hlo_op": "dot.3"}},
          {"name": "k2", "dur": 30.0, "args": {"hlo_op": "dot.3"}},
          {"name": "k3", "dur": 10.0, "args": {"hlo_op": "copy.1"}}]
    s = summarise(ev, op_names(HLO), calls=2, depth=4, kernels=True)
    assert s["device_us_per_call"] == pytest.approx(40.0) and s["ops_per_call"] == 2
    top = s["parts"][0]
    assert top["part"] == "TokenTransformer/blocks/*/cross" and top["us_per_call"] == pytest.approx(30.0)
    assert {p["part"] for p in s["parts"]} == {"TokenTransformer/blocks/*/cross", "ConvNeXt/stages_2/layers_*/gelu",
                                               "[copy]"}
    assert s["events_without_hlo_metadata"] == 1
    assert s["kernels"][0] == {"kernel": "k2", "us_per_call": 30.0}

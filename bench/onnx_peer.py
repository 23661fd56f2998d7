"""The exported int8 network as ONNX graphs for onnxruntime, built from the export folder with
onnx.helper, as reference backends. Two graphs (GRAPHS):

"integer": the contract's arithmetic in integer ops. Clip(±127·s_in0) -> QuantizeLinear(s_in0)
gives layer 1's int8 inputs; per layer l, MatMulInteger(q, W_l^T int8) -> int32 accumulator ->
Relu (int32) -> Cast float -> Mul deq_l; hidden layers then QuantizeLinear(s_in_{l+1}) (y >= 0,
so its saturation at 127 is the contract's clamp) into the next layer's int8; log1p models end
with Exp - 1, sqrt models with Mul(y, y). The matrix products run as onnxruntime's integer GEMM
(the optimized graph keeps MatMulInteger; bench lists the op types that ran).

"qcdq": the same network as Q/DQ pairs around float MatMuls. Per layer l: x -> Clip(±127·s_in) -> QuantizeLinear(s_in, int8 0) -> DequantizeLinear ->
MatMul(DequantizeLinear(W_l^T int8, s_w)) -> Relu; the output space's decode as above. The clip
before the quantizer keeps the narrow range [-127, 127] without breaking the Q/DQ pair that
onnxruntime fuses into integer kernels. QuantizeLinear divides by the scale (the contract
multiplies by inv_s), so rare ties round differently; bench reports the agreement.

A wide output-layer input (model.json in_bits 9-12), which no int8 operator holds: in both graphs
that input is Div(s_in) -> Round (half to even) -> Clip(0, qmax), and the output layer a float
MatMul of those integers against the int8 weights as floats (exact: every sum is below 2^24),
then Relu and Mul deq (integer) or Mul s_in·s_w as one deq (qcdq)."""
from __future__ import annotations

import numpy as np

from pipeline.formats.export import ExportedModel
from pipeline.reference import INPUT_BITS, output_input_bits, qmax_of


GRAPHS = ("integer", "qcdq")


def _finish(model: ExportedModel, nodes: list, inits: list, x: str, name: str):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    if model.output_space == "log1p":
        inits.append(numpy_helper.from_array(np.array(1.0, np.float32), "one"))
        nodes += [helper.make_node("Exp", [x], ["ex"]), helper.make_node("Sub", ["ex", "one"], ["rgb"])]
    elif model.output_space == "sqrt":
        nodes.append(helper.make_node("Mul", [x, x], ["rgb"]))
    else:
        nodes.append(helper.make_node("Identity", [x], ["rgb"]))
    graph = helper.make_graph(
        nodes, name,
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["n", model.layer_sizes[0]])],
        [helper.make_tensor_value_info("rgb", TensorProto.FLOAT, ["n", model.layer_sizes[-1]])],
        initializer=inits)
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="infer_cuda")
    onnx.checker.check_model(m)
    return m


def build_integer(model: ExportedModel):
    from onnx import TensorProto, helper, numpy_helper

    s0 = np.float32(model.s_in[0])
    inits = [numpy_helper.from_array(np.array(s0, np.float32), "s_in_0"),
             numpy_helper.from_array(np.array(0, np.int8), "zp"),
             numpy_helper.from_array(np.array(np.float32(-127) * s0, np.float32), "lo_0"),
             numpy_helper.from_array(np.array(np.float32(127) * s0, np.float32), "hi_0")]
    nodes = [helper.make_node("Clip", ["features", "lo_0", "hi_0"], ["xc_0"]),
             helper.make_node("QuantizeLinear", ["xc_0", "s_in_0", "zp"], ["q_0"])]
    last = len(model.weights) - 1
    wide = output_input_bits(model) > INPUT_BITS
    for l, w in enumerate(model.weights):
        # deq_l [out]: output row o's factor, broadcast over the batch by Mul.
        inits.append(numpy_helper.from_array(np.asarray(model.deq[l], np.float32), f"deq_{l}"))
        if l == last and wide:
            inits.append(numpy_helper.from_array(np.ascontiguousarray(w.T.astype(np.float32)), f"w_{l}"))
            nodes += [helper.make_node("MatMul", [f"q_{l}", f"w_{l}"], [f"acc_{l}"]),
                      helper.make_node("Relu", [f"acc_{l}"], [f"f_{l}"])]
        else:
            inits.append(numpy_helper.from_array(np.ascontiguousarray(w.T.astype(np.int8)), f"w_{l}"))
            nodes += [helper.make_node("MatMulInteger", [f"q_{l}", f"w_{l}", "zp", "zp"], [f"acc_{l}"]),
                      helper.make_node("Relu", [f"acc_{l}"], [f"r_{l}"]),
                      helper.make_node("Cast", [f"r_{l}"], [f"f_{l}"], to=TensorProto.FLOAT)]
        nodes.append(helper.make_node("Mul", [f"f_{l}", f"deq_{l}"], [f"y_{l}"]))
        if l + 1 == last and wide:
            inits += _wide_input_inits(model, l + 1)
            nodes += _wide_input_nodes(f"y_{l}", l + 1, f"q_{l + 1}")
        elif l < last:
            inits.append(numpy_helper.from_array(np.array(np.float32(model.s_in[l + 1]), np.float32), f"s_in_{l + 1}"))
            nodes.append(helper.make_node("QuantizeLinear", [f"y_{l}", f"s_in_{l + 1}", "zp"], [f"q_{l + 1}"]))
    return _finish(model, nodes, inits, f"y_{last}", "qtp_int8_mlp_integer")


def _wide_input_inits(model: ExportedModel, l: int) -> list:
    from onnx import numpy_helper

    qmax = np.float32(qmax_of(output_input_bits(model)))
    return [numpy_helper.from_array(np.array(np.float32(model.s_in[l]), np.float32), f"s_in_{l}"),
            numpy_helper.from_array(np.array(np.float32(0), np.float32), f"lo_{l}"),
            numpy_helper.from_array(np.array(qmax, np.float32), f"hi_{l}")]


def _wide_input_nodes(x: str, l: int, out: str) -> list:
    """x >= 0 -> its integers of the wide input as floats: Clip(Round(x / s_in), 0, qmax)."""
    from onnx import helper

    return [helper.make_node("Div", [x, f"s_in_{l}"], [f"z_{l}"]),
            helper.make_node("Round", [f"z_{l}"], [f"zr_{l}"]),
            helper.make_node("Clip", [f"zr_{l}", f"lo_{l}", f"hi_{l}"], [out])]


def build_model(model: ExportedModel, graph: str = "qcdq"):
    """The ONNX model of `graph` (GRAPHS) for the export."""
    if graph not in GRAPHS:
        raise ValueError(f"onnx graph {graph!r} is not one of {', '.join(GRAPHS)}")
    if graph == "integer":
        return build_integer(model)
    from onnx import helper, numpy_helper

    nodes, inits = [], []
    x = "features"
    last = len(model.weights) - 1
    for l, w in enumerate(model.weights):
        s_in, s_w = np.float32(model.s_in[l]), np.asarray(model.s_w[l], np.float32)   # s_w [out]
        if l == last and output_input_bits(model) > INPUT_BITS:   # the wide input's float path
            inits += _wide_input_inits(model, l) + [
                numpy_helper.from_array(np.ascontiguousarray(w.T.astype(np.float32)), f"w_{l}"),
                numpy_helper.from_array(np.asarray(model.deq[l], np.float32), f"deq_{l}")]
            nodes += _wide_input_nodes(x, l, f"xq_{l}") + [
                helper.make_node("MatMul", [f"xq_{l}", f"w_{l}"], [f"mm_{l}"]),
                helper.make_node("Relu", [f"mm_{l}"], [f"r_{l}"]),
                helper.make_node("Mul", [f"r_{l}", f"deq_{l}"], [f"a_{l}"])]
            x = f"a_{l}"
            continue
        inits += [
            numpy_helper.from_array(np.array(s_in, np.float32), f"s_in_{l}"),
            numpy_helper.from_array(np.array(s_w, np.float32), f"s_w_{l}"),
            numpy_helper.from_array(np.array(0, np.int8), f"zp_{l}"),
            numpy_helper.from_array(np.zeros(s_w.shape, np.int8), f"wzp_{l}"),
            numpy_helper.from_array(np.array(np.float32(-127) * s_in, np.float32), f"lo_{l}"),
            numpy_helper.from_array(np.array(np.float32(127) * s_in, np.float32), f"hi_{l}"),
            numpy_helper.from_array(np.ascontiguousarray(w.T.astype(np.int8)), f"w_{l}"),
        ]
        nodes += [
            helper.make_node("Clip", [x, f"lo_{l}", f"hi_{l}"], [f"xc_{l}"]),
            helper.make_node("QuantizeLinear", [f"xc_{l}", f"s_in_{l}", f"zp_{l}"], [f"xq_{l}"]),
            helper.make_node("DequantizeLinear", [f"xq_{l}", f"s_in_{l}", f"zp_{l}"], [f"xd_{l}"]),
            # Per-axis: w_l^T is [in, out], its scale one per output column (axis 1); the
            # zero point per axis too, as DequantizeLinear wants its shape to match the scale's.
            helper.make_node("DequantizeLinear", [f"w_{l}", f"s_w_{l}", f"wzp_{l}"], [f"wd_{l}"], axis=1),
            helper.make_node("MatMul", [f"xd_{l}", f"wd_{l}"], [f"mm_{l}"]),
            helper.make_node("Relu", [f"mm_{l}"], [f"a_{l}"]),
        ]
        x = f"a_{l}"
    return _finish(model, nodes, inits, x, "qtp_int8_mlp")


def session(model: ExportedModel, threads: int = 2, graph: str = "qcdq"):
    import onnxruntime as ort

    opts = ort.SessionOptions()
    opts.intra_op_num_threads = threads
    opts.inter_op_num_threads = 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(build_model(model, graph).SerializeToString(), opts, providers=["CPUExecutionProvider"])


def optimized_op_types(model: ExportedModel, threads: int = 2, graph: str = "qcdq") -> dict[str, int]:
    """The op types (domain-qualified where not the default domain) of the graph onnxruntime
    actually runs after its optimizations, with their counts: whether the Q/DQ pairs became
    integer kernels or stayed DequantizeLinear -> float MatMul."""
    import os
    import tempfile

    import onnx
    import onnxruntime as ort

    with tempfile.TemporaryDirectory(prefix="ort-opt-") as tmp:
        path = os.path.join(tmp, "optimized.onnx")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = threads
        opts.inter_op_num_threads = 1
        opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
        opts.optimized_model_filepath = path
        opts.log_severity_level = 3     # its note on hardware-specific saved graphs is expected here
        ort.InferenceSession(build_model(model, graph).SerializeToString(), opts,
                             providers=["CPUExecutionProvider"])
        graph = onnx.load(path).graph
    counts: dict[str, int] = {}
    for node in graph.node:
        name = node.op_type if node.domain in ("", "ai.onnx") else f"{node.domain}.{node.op_type}"
        counts[name] = counts.get(name, 0) + 1
    return dict(sorted(counts.items()))

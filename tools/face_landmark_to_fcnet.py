#!/usr/bin/env python3
"""Convert MediaPipe's face_landmark.tflite (Apache-2.0, shipped in the `mediapipe` PyPI wheel,
mediapipe/modules/face_landmark/) into facecall's .fcnet: a JSON graph plus the weights as
float16, the precision the .tflite stores them in (its DEQUANTIZE ops are folded, so the
conversion is lossless).

    pip download --no-deps mediapipe==0.10.21 && unzip -j mediapipe-*.whl \
        'mediapipe/modules/face_landmark/face_landmark.tflite' \
        'mediapipe/tasks/metadata/schema_py_generated.py'
    pip install flatbuffers numpy
    python3 tools/face_landmark_to_fcnet.py face_landmark.tflite assets/face_landmark/face_landmark.fcnet

Format: b"FCNET001", u32 LE header length, the UTF-8 JSON header, then the f16 LE blob.
Header: {"input": t, "outputs": [t...], "tensors": [{"shape": [...], "data": [offset, count]}
(constants; offset and count in f16 values) or {"shape": [...]}], "ops": [{"op": ..., "inputs":
[...], "output": t, ...}]} with ops conv / dwconv (NHWC; "stride", "same"), prelu, add,
maxpool ("size", "stride", "same") and pad ("pads": [[before, after] per axis]).
"""
import json
import os
import struct
import sys

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.abspath(sys.argv[1])))
import schema_py_generated as S  # noqa: E402  (the TFLite schema, from the same wheel)

src, dst = sys.argv[1], sys.argv[2]
m = S.ModelT.InitFromObj(S.Model.GetRootAsModel(open(src, "rb").read(), 0))
names = {v: k for k, v in S.BuiltinOperator.__dict__.items() if not k.startswith("_")}
# Older converters filled only deprecated_builtin_code.
code = [names[max(c.builtinCode, c.deprecatedBuiltinCode)] for c in m.operatorCodes]
sg = m.subgraphs[0]


def const(t):
    b = m.buffers[sg.tensors[t].buffer].data
    return None if b is None else bytes(b)


alias = {}  # DEQUANTIZE output -> its f16 constant
blob, tensors, index = [], [], {}


def tensor(t):
    t = alias.get(t, t)
    if t in index:
        return index[t]
    st = sg.tensors[t]
    entry = {"shape": [int(d) for d in st.shape]}
    data = const(t)
    if data is not None:
        if st.type == S.TensorType.FLOAT16:
            v = np.frombuffer(data, dtype="<f2")
        elif st.type == S.TensorType.FLOAT32:
            v = np.frombuffer(data, dtype="<f4").astype("<f2")
        else:
            raise SystemExit(f"tensor {t}: constant of type {st.type}")
        entry["data"] = [sum(len(b) for b in blob), int(v.size)]
        blob.append(v)
    index[t] = len(tensors)
    tensors.append(entry)
    return index[t]


ops = []
for o in sg.operators:
    op, opt = code[o.opcodeIndex], o.builtinOptions
    if op == "DEQUANTIZE":
        alias[o.outputs[0]] = o.inputs[0]
        continue
    if getattr(opt, "fusedActivationFunction", 0) != 0:
        raise SystemExit(f"{op}: fused activation {opt.fusedActivationFunction} not supported")
    rec = {"output": None}
    if op in ("CONV_2D", "DEPTHWISE_CONV_2D"):
        assert opt.strideH == opt.strideW and opt.dilationHFactor == opt.dilationWFactor == 1
        if op == "DEPTHWISE_CONV_2D":
            assert opt.depthMultiplier == 1
        rec.update(op="conv" if op == "CONV_2D" else "dwconv", stride=int(opt.strideH),
                   same=opt.padding == S.Padding.SAME, inputs=[tensor(i) for i in o.inputs])
    elif op == "PRELU" or op == "ADD":
        rec.update(op=op.lower(), inputs=[tensor(i) for i in o.inputs])
    elif op == "MAX_POOL_2D":
        assert opt.strideH == opt.strideW and opt.filterHeight == opt.filterWidth
        rec.update(op="maxpool", size=int(opt.filterHeight), stride=int(opt.strideH),
                   same=opt.padding == S.Padding.SAME, inputs=[tensor(o.inputs[0])])
    elif op == "PAD":
        pads = np.frombuffer(const(o.inputs[1]), dtype="<i4").reshape(-1, 2)
        rec.update(op="pad", pads=pads.tolist(), inputs=[tensor(o.inputs[0])])
    else:
        raise SystemExit(f"operator {op} not supported")
    rec["output"] = tensor(o.outputs[0])
    ops.append(rec)

header = {
    "source": os.path.basename(src),
    "input": tensor(sg.inputs[0]),
    "outputs": [tensor(t) for t in sg.outputs],
    "tensors": tensors,
    "ops": ops,
}
h = json.dumps(header, separators=(",", ":")).encode()
with open(dst, "wb") as f:
    f.write(b"FCNET001" + struct.pack("<I", len(h)) + h)
    f.write(np.concatenate(blob).astype("<f2").tobytes())
print(f"{len(ops)} ops, {len(tensors)} tensors, {sum(b.size for b in blob)} weights -> {dst}")

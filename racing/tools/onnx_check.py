#!/usr/bin/env python3
"""Runs ONNX models written by `export` (racing/src/onnx.rs) with onnxruntime.

Usage: python3 racing/tools/onnx_check.py CASES.json OUT.json

CASES.json is a list of {"model": path, "rows": N, "obs_dim": n, "cond_dim": d,
"obs": [N * n floats, row-major], "cond": [N * d floats]}. For each case the script checks the
model's interface (inputs `obs` [N, n] and `cond` [N, d] float32 with a dynamic batch
dimension, output `action` [N, a] float32), runs the whole batch once and the first rows one
at a time (the same values either way), and writes OUT.json: a list of {"action": [N * a
floats], "action_dim": a}. Exits 2 if onnxruntime or numpy is missing, 1 on a check failure.
"""
import json
import sys

try:
    import numpy as np
    import onnxruntime as ort
except ImportError as e:  # the Rust test skips on exit code 2
    print("onnx_check: %s" % e, file=sys.stderr)
    sys.exit(2)


def fail(msg):
    print("onnx_check: " + msg, file=sys.stderr)
    sys.exit(1)


def check_interface(sess, n, d):
    ins = {i.name: i for i in sess.get_inputs()}
    outs = sess.get_outputs()
    if sorted(ins) != ["cond", "obs"]:
        fail("inputs are %s, expected obs and cond" % sorted(ins))
    for name, width in (("obs", n), ("cond", d)):
        i = ins[name]
        if i.type != "tensor(float)" or len(i.shape) != 2 or i.shape[1] != width:
            fail("input %s is %s %s, expected float [N, %d]" % (name, i.type, i.shape, width))
        if isinstance(i.shape[0], int):
            fail("input %s has a fixed batch size %s" % (name, i.shape[0]))
    if len(outs) != 1 or outs[0].name != "action" or outs[0].type != "tensor(float)":
        fail("outputs are %s, expected one float `action`" % [(o.name, o.type) for o in outs])


def main():
    cases = json.load(open(sys.argv[1]))
    results = []
    for c in cases:
        n, d, rows = c["obs_dim"], c["cond_dim"], c["rows"]
        opts = ort.SessionOptions()
        opts.log_severity_level = 3
        sess = ort.InferenceSession(c["model"], opts, providers=["CPUExecutionProvider"])
        check_interface(sess, n, d)
        obs = np.asarray(c["obs"], dtype=np.float32).reshape(rows, n)
        cond = np.asarray(c["cond"], dtype=np.float32).reshape(rows, d)
        (action,) = sess.run(["action"], {"obs": obs, "cond": cond})
        if action.dtype != np.float32 or action.ndim != 2 or action.shape[0] != rows:
            fail("%s: action has dtype %s shape %s" % (c["model"], action.dtype, action.shape))
        for r in range(min(rows, 8)):
            (one,) = sess.run(["action"], {"obs": obs[r : r + 1], "cond": cond[r : r + 1]})
            if np.max(np.abs(one[0] - action[r])) > 1e-6:
                fail("%s: row %d alone differs from the batch" % (c["model"], r))
        results.append(
            {"action": [float(v) for v in action.reshape(-1)], "action_dim": int(action.shape[1])}
        )
    json.dump(results, open(sys.argv[2], "w"))
    print("onnx_check: onnxruntime %s, %d models, %d rows" % (
        ort.__version__, len(cases), sum(c["rows"] for c in cases)))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Independent pure-Python implementation of the policy forward documented in the `policies`
crate docs (section "Rebuilding a saved network elsewhere"). Reads a safetensors file written
by `Policy::save` with nothing but the standard library and returns the mean action.

Usage: python3 tools/reference_forward.py <dir written by the export_reference example>
Checks every case in <dir>/cases.json and prints the largest absolute difference.
"""
import json, math, struct, sys


def load(path):
    with open(path, "rb") as f:
        data = f.read()
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    meta = header.pop("__metadata__")
    body = data[8 + n :]
    tensors = {}
    for name, info in header.items():
        assert info["dtype"] == "F32"
        a, b = info["data_offsets"]
        vals = list(struct.unpack("<%df" % ((b - a) // 4), body[a:b]))
        tensors[name] = (info["shape"], vals)
    return json.loads(meta["config"]), tensors


def act_fn(spec):
    k = spec["kind"]
    if k == "leaky_relu":
        s = spec["negative_slope"]
        return lambda x: x if x >= 0 else s * x
    if k == "relu":
        return lambda x: max(x, 0.0)
    if k == "tanh":
        return math.tanh
    return lambda x: x


def linear(t, prefix, x):
    (o, i), w = t[prefix + ".weight"]
    _, b = t[prefix + ".bias"]
    return [b[r] + sum(w[r * i + c] * x[c] for c in range(i)) for r in range(o)]


def forward(cfg, t, obs, cond):
    f = act_fn(cfg["activation"])
    arch = cfg["architecture"]
    _, mu = t["obs_norm.mean"]
    _, sd = t["obs_norm.std"]
    x = [(o - m) / s for o, m, s in zip(obs, mu, sd)]
    ranges = cfg["conditioning"]["ranges"]
    bins = cfg["conditioning"]["bins"]
    cont = []
    def warp(r, x):
        # CondRange::warped: ln(x - shift) for a log warp, floored at (lo - shift) / 100
        w = r.get("warp")
        if w is None:
            return x
        shift = w["log"]["shift"]
        return math.log(max(x - shift, (r["lo"] - shift) * 0.01))

    for z, r in zip(cond, ranges):
        lo, hi = warp(r, r["lo"]), warp(r, r["hi"])
        s = 2.0 / (hi - lo)
        cont.append(warp(r, z) * s + (-lo * s - 1.0))
    hot, ks = [], []
    for z, r, k in zip(cond, ranges, bins):
        lo, hi = warp(r, r["lo"]), warp(r, r["hi"])
        u = math.floor((warp(r, z) - lo) / (hi - lo) * k)
        u = 0 if math.isnan(u) or u < 0 else min(int(u), k - 1)
        ks.append(u)
        hot += [1.0 if j == u else 0.0 for j in range(k)]
    e = hot if arch.endswith("-d") else cont
    inp = x + e if arch in ("naive-c", "naive-d", "film*-c", "film*-d") else x
    h1 = [f(v) for v in linear(t, "fc1", inp)]
    if arch.startswith("film"):
        g = e
        gen = cfg["film_generator"]
        if gen["kind"] == "mlp":
            fg = act_fn(gen["activation"])
            for i in range(gen["hidden_layers"]):
                g = [fg(v) for v in linear(t, "film.generator.hidden%d" % i, g)]
        g = linear(t, "film.generator.out", g)
        w = len(h1)
        h1 = [(1.0 + g[i]) * h1[i] + g[w + i] for i in range(w)]
    h2 = [f(v) for v in linear(t, "fc2", h1)]
    if arch == "multihead-d":
        j = 0
        for u, k in zip(ks, bins):
            j = j * k + u
        (_, a, w), hw = t["heads.weight"]
        _, hb = t["heads.bias"]
        return [hb[j * a + r] + sum(hw[(j * a + r) * w + c] * h2[c] for c in range(w)) for r in range(a)]
    return linear(t, "out", h2)


def main():
    d = sys.argv[1]
    cases = json.load(open(d + "/cases.json"))
    worst = 0.0
    for c in cases:
        cfg, t = load(c["file"])
        got = forward(cfg, t, c["obs"], c["cond"])
        worst = max(worst, max(abs(a - b) for a, b in zip(got, c["action"])))
    print("cases: %d, max |python - DeployPolicy| = %.3g" % (len(cases), worst))
    sys.exit(0 if worst <= 1e-4 else 1)


if __name__ == "__main__":
    main()

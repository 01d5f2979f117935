#!/usr/bin/env python3
"""Train the three built-in instruction followers and export them to ONNX.

    python3 scripts/train_followers.py            # all three, into models/followers/
    python3 scripts/train_followers.py --models xmodal --epochs 4   # one, quicker

The features are computed by Rust (`flexvln follower dataset`), so that training and the
pipeline's inference see exactly the same numbers; this script only fits and exports.
Each model is a small MLP that scores one row per choice of a step (a neighbour, a frontier
viewpoint, or stop); a softmax over the rows of a step is the policy, trained by imitation
of the shortest-path teacher on R2R train, then one DAgger round (roll-outs with the model,
labels from the teacher). Seeds are fixed; numpy and onnx are the only dependencies.

Half of the instructions (--split-share) are rolled out as the pipeline gives guidance: cut
into 2-3 sub-guidances at clause boundaries, each ending at the ground-truth viewpoint its
share of the words reaches; the follower gets one at a time after the earlier ones (all so
far, joined, the current one marked) and keeps its map, as in the paper's "map + multi". The
rows say which is which (feature `is_instruction`, version 3): a whole instruction as a
dataset gives it, or a guidance as the planner gives it, so that a model trained on short
sub-guidances does not stop as early after a short dataset instruction. Each
round is validated on R2R val_seen both ways (whole instructions, and split with
`flexvln follower validate --segmented`), and the round with the best mean SR is kept.

Written per model to <out>/<name>/: model.onnx (input `features` f32 [rows, width], output
`scores` f32 [rows]), vocab.txt, meta.json, and reference.json (recorded inputs with the
numpy outputs, which the Rust test compares with ONNX Runtime's).
"""
import argparse
import json
import os
import subprocess
import sys
import time

import numpy as np

# Per model: vocabulary size, hidden sizes, seed. They differ on purpose (see features.rs).
MODELS = {
    "xmodal": {"vocab": 80, "hidden": [128, 64], "seed": 1},
    "history": {"vocab": 120, "hidden": [96, 48], "seed": 2},
    "topo": {"vocab": 60, "hidden": [128, 64], "seed": 3},
}


def run(cmd):
    print("+", " ".join(cmd), flush=True)
    out = subprocess.run(cmd, check=True, stdout=subprocess.PIPE, text=True).stdout
    return out.strip().splitlines()[-1] if out.strip() else ""


def load(d):
    meta = json.load(open(os.path.join(d, "meta.json")))
    w = meta["width"]
    rows = np.fromfile(os.path.join(d, "rows.f32"), dtype="<f4").reshape(-1, w)
    groups = np.fromfile(os.path.join(d, "groups.u32"), dtype="<u4").astype(np.int64)
    labels = np.fromfile(os.path.join(d, "labels.u32"), dtype="<u4").astype(np.int64)
    assert groups.sum() == rows.shape[0], f"{d}: groups do not add up to the rows"
    return meta, rows, groups, labels


def concat(parts):
    rows = np.concatenate([p[0] for p in parts])
    groups = np.concatenate([p[1] for p in parts])
    labels = np.concatenate([p[2] for p in parts])
    return rows, groups, labels


class Mlp:
    """x -> relu(x W1 + b1) -> relu(. W2 + b2) -> . w3 + b3, with input normalisation."""

    def __init__(self, width, hidden, rng, mean, std):
        sizes = [width] + hidden + [1]
        self.W = [rng.normal(0, np.sqrt(2.0 / a), (a, b)).astype(np.float32) for a, b in zip(sizes[:-1], sizes[1:])]
        self.b = [np.zeros(b, np.float32) for b in sizes[1:]]
        self.mean, self.std = mean.astype(np.float32), std.astype(np.float32)
        self.m = [np.zeros_like(p) for p in self.W + self.b]
        self.v = [np.zeros_like(p) for p in self.W + self.b]
        self.t = 0

    def forward(self, x):
        h = (x - self.mean) / self.std
        acts = [h]
        for i, (W, b) in enumerate(zip(self.W, self.b)):
            h = h @ W + b
            if i < len(self.W) - 1:
                h = np.maximum(h, 0)
            acts.append(h)
        return h[:, 0], acts

    def step(self, acts, dscore, lr, wd=1e-5):
        grads_W, grads_b = [], []
        d = dscore[:, None]
        for i in reversed(range(len(self.W))):
            grads_W.append(acts[i].T @ d + wd * self.W[i])
            grads_b.append(d.sum(0))
            if i > 0:
                d = (d @ self.W[i].T) * (acts[i] > 0)
        grads = list(reversed(grads_W)) + list(reversed(grads_b))
        params = self.W + self.b
        self.t += 1
        b1, b2 = 0.9, 0.999
        for j, (p, g) in enumerate(zip(params, grads)):
            self.m[j] = b1 * self.m[j] + (1 - b1) * g
            self.v[j] = b2 * self.v[j] + (1 - b2) * g * g
            mh = self.m[j] / (1 - b1 ** self.t)
            vh = self.v[j] / (1 - b2 ** self.t)
            p -= (lr * mh / (np.sqrt(vh) + 1e-8)).astype(np.float32)

    def folded(self):
        """The first layer with the normalisation folded in (what the ONNX graph holds)."""
        W1 = self.W[0] / self.std[:, None]
        b1 = self.b[0] - (self.mean / self.std) @ self.W[0]
        return [W1.astype(np.float32)] + self.W[1:], [b1.astype(np.float32)] + self.b[1:]


def group_softmax_grad(scores, groups, labels):
    """Mean cross-entropy over steps and d loss / d score, for rows grouped by step."""
    off = np.concatenate([[0], np.cumsum(groups)[:-1]])
    mx = np.maximum.reduceat(scores, off)
    e = np.exp(scores - np.repeat(mx, groups))
    z = np.add.reduceat(e, off)
    p = e / np.repeat(z, groups)
    idx = off + labels
    loss = -np.mean(np.log(p[idx] + 1e-12))
    d = p.copy()
    d[idx] -= 1.0
    return loss, d / len(groups), p


def accuracy(model, rows, groups, labels, batch=200000):
    scores = np.concatenate([model.forward(rows[i:i + batch])[0] for i in range(0, len(rows), batch)])
    off = np.concatenate([[0], np.cumsum(groups)[:-1]])
    correct = 0
    for o, g, l in zip(off, groups, labels):
        correct += int(np.argmax(scores[o:o + g]) == l)
    return correct / max(len(groups), 1)


def train(model, rows, groups, labels, epochs, rng, lr=3e-3, steps_per_batch=512):
    off = np.concatenate([[0], np.cumsum(groups)[:-1]])
    n = len(groups)
    for ep in range(epochs):
        order = rng.permutation(n)
        total, count = 0.0, 0
        lr_ep = lr * (0.5 ** ep)
        for s in range(0, n, steps_per_batch):
            steps = order[s:s + steps_per_batch]
            g = groups[steps]
            starts = off[steps]
            idx = np.repeat(starts - np.concatenate([[0], np.cumsum(g)[:-1]]), g) + np.arange(g.sum())
            scores, acts = model.forward(rows[idx])
            loss, d, _ = group_softmax_grad(scores, g, labels[steps])
            model.step(acts, d.astype(np.float32), lr_ep)
            total += loss * len(steps)
            count += len(steps)
        print(f"  epoch {ep + 1}/{epochs}: loss {total / count:.4f}", flush=True)


def export(model, path, width):
    import onnx
    from onnx import TensorProto, helper, numpy_helper

    Ws, bs = model.folded()
    nodes, inits = [], []
    x = "features"
    for i, (W, b) in enumerate(zip(Ws, bs)):
        inits += [numpy_helper.from_array(W, f"W{i}"), numpy_helper.from_array(b, f"b{i}")]
        y = f"h{i}"
        nodes.append(helper.make_node("Gemm", [x, f"W{i}", f"b{i}"], [y]))
        if i < len(Ws) - 1:
            nodes.append(helper.make_node("Relu", [y], [y + "r"]))
            y += "r"
        x = y
    inits.append(numpy_helper.from_array(np.array([-1], np.int64), "shape"))
    nodes.append(helper.make_node("Reshape", [x, "shape"], ["scores"]))
    graph = helper.make_graph(
        nodes,
        "flexvln_follower",
        [helper.make_tensor_value_info("features", TensorProto.FLOAT, ["rows", width])],
        [helper.make_tensor_value_info("scores", TensorProto.FLOAT, ["rows"])],
        inits,
    )
    m = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 13)], producer_name="flexvln-train_followers")
    m.ir_version = 8
    onnx.checker.check_model(m)
    onnx.save(m, path)


def numpy_scores(model, x):
    """What the exported graph computes, in numpy (float32 throughout)."""
    Ws, bs = model.folded()
    h = x.astype(np.float32)
    for i, (W, b) in enumerate(zip(Ws, bs)):
        h = h @ W + b
        if i < len(Ws) - 1:
            h = np.maximum(h, 0)
    return h[:, 0]


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default="target/release/flexvln")
    ap.add_argument("--work", default="target/follower-training")
    ap.add_argument("--out", default="models/followers")
    ap.add_argument("--models", default="xmodal,history,topo")
    ap.add_argument("--epochs", type=int, default=3)
    ap.add_argument("--dagger", type=int, default=1, help="DAgger rounds after the teacher round")
    ap.add_argument("--limit", type=int, default=None, help="train on the first N instructions only")
    ap.add_argument("--split-share", type=float, default=0.5,
                    help="share of instructions rolled out as 2-3 concatenated sub-guidances")
    args = ap.parse_args()
    for name in args.models.split(","):
        cfg = MODELS[name]
        rng = np.random.default_rng(cfg["seed"])
        work = os.path.join(args.work, name)
        out = os.path.join(args.out, name)
        os.makedirs(out, exist_ok=True)
        lim = ["--limit", str(args.limit)] if args.limit else []
        lim += ["--split-share", str(args.split_share)]
        t0 = time.time()
        run([args.bin, "follower", "dataset", "--kind", name, "--vocab-size", str(cfg["vocab"]), "--noise", "0,0.3",
             "--seed", str(cfg["seed"]), "--out", os.path.join(work, "train0")] + lim)
        vocab = os.path.join(work, "train0", "vocab.txt")
        run([args.bin, "follower", "dataset", "--kind", name, "--vocab", vocab, "--split", "val_seen", "--noise", "0",
             "--split-share", str(args.split_share), "--out", os.path.join(work, "val")])
        meta, *train0 = load(os.path.join(work, "train0"))
        _, *val = load(os.path.join(work, "val"))
        width = meta["width"]
        rows = train0[0]
        mean = rows.mean(0)
        std = rows.std(0)
        std[std < 1e-6] = 1.0
        model = Mlp(width, cfg["hidden"], rng, mean, std)
        parts = [train0]
        history = []
        best = None
        for rnd in range(args.dagger + 1):
            # Round 0 fits the teacher's roll-outs; each DAgger round adds the states the
            # model itself reaches (with the teacher's labels) and fine-tunes on everything
            # gathered so far, at a lower rate. The round with the best val_seen SR is kept.
            data = concat(parts)
            print(f"{name}: round {rnd}: {len(data[1])} steps, {len(data[0])} rows x {width}", flush=True)
            if rnd == 0:
                train(model, *data, epochs=args.epochs, rng=rng)
            else:
                train(model, *data, epochs=max(args.epochs - 1, 1), rng=rng, lr=1e-3)
            acc = accuracy(model, *val)
            trial = os.path.join(work, f"round{rnd}")
            os.makedirs(trial, exist_ok=True)
            export(model, os.path.join(trial, "model.onnx"), width)
            with open(os.path.join(trial, "vocab.txt"), "w") as f:
                f.write(open(vocab).read())
            write_meta(trial, name, meta, cfg, args, history, None)
            res = json.loads(run([args.bin, "follower", "validate", "--model", trial, "--split", "val_seen"]))
            seg = json.loads(run([args.bin, "follower", "validate", "--model", trial, "--split", "val_seen", "--segmented"]))
            keys = ("sr", "osr", "spl", "ne", "tl", "ndtw")
            history.append({"round": rnd, "val_seen_teacher_forced_accuracy": round(acc, 4),
                            "val_seen": {k: round(res[k], 2) for k in keys if k in res},
                            "val_seen_segmented": {k: round(seg[k], 2) for k in keys + ("subgoal_sr",) if k in seg}})
            score = (res["sr"] + seg["sr"]) / 2
            print(f"{name}: round {rnd}: val_seen step accuracy {acc:.4f}, SR {res['sr']:.2f}, "
                  f"segmented SR {seg['sr']:.2f} (sub-goals {seg['subgoal_sr']:.2f})", flush=True)
            if best is None or score > best[0]:
                best = (score, rnd, [w.copy() for w in model.W], [b.copy() for b in model.b])
                for f in ("model.onnx", "vocab.txt"):
                    with open(os.path.join(trial, f), "rb") as src, open(os.path.join(out, f), "wb") as dst:
                        dst.write(src.read())
            if rnd < args.dagger:
                d = os.path.join(work, f"dagger{rnd + 1}")
                run([args.bin, "follower", "dataset", "--kind", name, "--vocab", vocab, "--policy", trial, "--noise", "0.05",
                     "--seed", str(cfg["seed"] + 100 * (rnd + 1)), "--out", d] + lim)
                _, *dag = load(d)
                parts.append(dag)
        # Back to the best round's weights, for the reference outputs.
        model.W, model.b = best[2], best[3]
        history.append({"kept_round": best[1]})
        # Recorded inputs for the Rust/ONNX Runtime equivalence test.
        pick = val[0][: 64]
        ref = {"width": width, "inputs": pick.round(6).tolist(), "scores": numpy_scores(model, pick.round(6)).tolist()}
        json.dump(ref, open(os.path.join(out, "reference.json"), "w"))
        write_meta(out, name, meta, cfg, args, history, time.time() - t0)
        print(f"{name}: done in {time.time() - t0:.0f} s -> {out}", flush=True)


def write_meta(out, name, meta, cfg, args, history, seconds):
    m = {
        "name": name,
        "kind": name,
        "feature_version": meta["feature_version"],
        "width": meta["width"],
        "vocab_size": meta["vocab_size"],
        "trained": {
            "data": "R2R train: shortest-path teacher roll-outs (noise 0 and 0.3), then DAgger rounds (the model's own roll-outs, noise 0.05, teacher labels); a share of the instructions split into 2-3 concatenated sub-guidances with the map kept, marked as guidance (is_instruction = 0), the others whole (is_instruction = 1)",
            "split_share": args.split_share,
            "kept_by": "best mean of val_seen SR (whole instructions) and val_seen segmented SR",
            "hidden": cfg["hidden"],
            "seed": cfg["seed"],
            "epochs": args.epochs,
            "dagger_rounds": args.dagger,
            "limit": args.limit,
            "rounds": history,
            "seconds": None if seconds is None else round(seconds),
            "command": "python3 scripts/train_followers.py",
        },
    }
    json.dump(m, open(os.path.join(out, "meta.json"), "w"), indent=1)


if __name__ == "__main__":
    sys.exit(main())

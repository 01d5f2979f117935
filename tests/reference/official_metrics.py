#!/usr/bin/env python3
"""Independent reference scorer used by the test suite to cross-check `flexvln score`.

It rebuilds the navigation graphs with networkx and scores a submission the way the
official evaluators do (R2R: Anderson et al. / DUET r2r/env.py; REVERIE: YuankaiQi/REVERIE
tasks/REVERIE/eval_release.py; CVDN: mmurray/cvdn tasks/NDH/eval.py), written from the
formulas, not copied. Usage:

    official_metrics.py DATASET SPLIT DATA_DIR SUBMISSION  ->  one JSON object on stdout
"""
import json
import math
import os
import sys

import networkx as nx
import numpy as np


def load_graph(data_dir, scan):
    with open(os.path.join(data_dir, "connectivity", f"{scan}_connectivity.json")) as f:
        data = json.load(f)
    g = nx.Graph()
    for item in data:
        if not item["included"]:
            continue
        for j, open_ in enumerate(item["unobstructed"]):
            if open_ and data[j]["included"]:
                a, b = item["pose"], data[j]["pose"]
                w = ((a[3] - b[3]) ** 2 + (a[7] - b[7]) ** 2 + (a[11] - b[11]) ** 2) ** 0.5
                g.add_edge(item["image_id"], data[j]["image_id"], weight=w)
    return dict(nx.all_pairs_dijkstra_path_length(g))


def collapse(path):
    out = []
    for vp in path:
        if not out or out[-1] != vp:
            out.append(vp)
    return out


def r2r(data_dir, split, sub):
    with open(os.path.join(data_dir, "r2r", f"R2R_{split}.json")) as f:
        gt = {}
        for item in json.load(f):
            for k in range(len(item["instructions"])):
                gt[f"{item['path_id']}_{k}"] = item
    dists = {}
    rows = []
    for entry in sub:
        item = gt[entry["instr_id"]]
        scan = item["scan"]
        if scan not in dists:
            dists[scan] = load_graph(data_dir, scan)
        d = dists[scan]
        path = collapse([s[0] for s in entry["trajectory"]])
        ref = item["path"]
        tl = sum(d[a][b] for a, b in zip(path[:-1], path[1:]))
        gl = sum(d[a][b] for a, b in zip(ref[:-1], ref[1:]))
        ne = d[path[-1]][ref[-1]]
        oe = min(d[p][ref[-1]] for p in path)
        sr = float(ne < 3.0)
        dtw = np.inf * np.ones((len(path) + 1, len(ref) + 1))
        dtw[0][0] = 0
        for i in range(1, len(path) + 1):
            for j in range(1, len(ref) + 1):
                dtw[i][j] = d[path[i - 1]][ref[j - 1]] + min(dtw[i - 1][j], dtw[i][j - 1], dtw[i - 1][j - 1])
        ndtw = math.exp(-dtw[len(path)][len(ref)] / (3.0 * len(ref)))
        rows.append(dict(tl=tl, ne=ne, sr=sr, osr=float(oe < 3.0), spl=sr * gl / max(tl, gl, 0.01), ndtw=ndtw, sdtw=sr * ndtw))
    return rows


def reverie(data_dir, split, sub):
    with open(os.path.join(data_dir, "reverie", "BBoxes.json")) as f:
        boxes = json.load(f)
    visible = {k: {o for o, info in v.items() if info["visible_pos"]} for k, v in boxes.items()}
    with open(os.path.join(data_dir, "reverie", f"REVERIE_{split}.json")) as f:
        gt = {}
        for item in json.load(f):
            for k in range(len(item["instructions"])):
                gt[f"{item['id']}_{k}"] = item
    dists = {}
    rows = []
    for entry in sub:
        item = gt[entry["instr_id"]]
        scan, obj = item["scan"], str(item["objId"])
        if scan not in dists:
            dists[scan] = load_graph(data_dir, scan)
        d = dists[scan]
        path = [s[0] for s in entry["trajectory"]]
        tl = sum(d[a][b] for a, b in zip(path[:-1], path[1:]))
        sp = d[item["path"][0]][item["path"][-1]]
        sr = float(obj in visible.get(f"{scan}_{path[-1]}", ()))
        osr = float(any(obj in visible.get(f"{scan}_{p}", ()) for p in path))
        rgs = float(str(entry["predObjId"]) == obj)
        rows.append(dict(tl=tl, sr=sr, osr=osr, spl=sr * sp / max(tl, sp), rgs=rgs, rgspl=rgs * sp / max(tl, sp)))
    return rows


def cvdn(data_dir, split, sub):
    with open(os.path.join(data_dir, "cvdn", f"NDH_{split}.json")) as f:
        gt = {item["inst_idx"]: item for item in json.load(f)}
    dists = {}
    rows = []
    for entry in sub:
        item = gt[entry["inst_idx"]]
        scan = item["scan"]
        if scan not in dists:
            dists[scan] = load_graph(data_dir, scan)
        d = dists[scan]
        path = [s[0] for s in entry["trajectory"]]
        tl = sum(d[a][b] for a, b in zip(path[:-1], path[1:]))
        start = item["start_pano"]["pano"]
        gp = min(d[start][e] for e in item["end_panos"]) - min(d[path[-1]][e] for e in item["end_panos"])
        rows.append(dict(tl=tl, gp=gp))
    return rows


def main():
    dataset, split, data_dir, sub_file = sys.argv[1:5]
    with open(sub_file) as f:
        sub = json.load(f)
    rows = {"r2r": r2r, "reverie": reverie, "cvdn": cvdn}[dataset](data_dir, split, sub)
    pct = {"sr", "osr", "spl", "ndtw", "sdtw", "rgs", "rgspl"}
    out = {"episodes": len(rows)}
    for key in rows[0]:
        mean = sum(r[key] for r in rows) / len(rows)
        out[key] = mean * 100 if key in pct else mean
    print(json.dumps(out))


if __name__ == "__main__":
    main()

#!/usr/bin/env python3
"""Reference values for tests/embedding.rs, from the Python stack the model was made for.

Tokenises with Hugging Face `tokenizers` (the same tokenizer.json), runs the same ONNX file
with Python onnxruntime 1.31.1, mean-pools over the attention mask and L2-normalises (as
sentence-transformers does for all-MiniLM-L6-v2), and prints Rust constants: the token ids
of a few strings and some dimensions of a few embeddings.

    bash scripts/setup_models.sh
    python3 -m pip install onnxruntime==1.31.1 numpy tokenizers
    python3 scripts/embedding_reference.py [models/minilm]
"""

import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import tokenizers
from tokenizers import Tokenizer

# Must match tests/embedding.rs.
TOKEN_STRINGS = [
    "toilet paper",
    "Bath cabinet, toilet#paper!",
    "Go to the café and find the naïve Zürich-style lamp.",
    "The unaffable 中文 word antidisestablishmentarianism?",
    "",
]
EMBED_STRINGS = [
    "toilet paper",
    "Walk into the bathroom and find the bath cabinet.",
    "kitchen counter",
]
DIMS = [0, 1, 2, 100, 200, 383]


def main() -> None:
    model_dir = Path(sys.argv[1] if len(sys.argv) > 1 else "models/minilm")
    tok = Tokenizer.from_file(str(model_dir / "tokenizer.json"))
    tok.no_padding()
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = 1
    sess = ort.InferenceSession(str(model_dir / "model.onnx"), opts, providers=["CPUExecutionProvider"])

    print(f"// Token ids from Hugging Face tokenizers {tokenizers.__version__}.")
    print("const TOKEN_IDS: &[(&str, &[i64])] = &[")
    for s in TOKEN_STRINGS:
        ids = tok.encode(s).ids
        print(f"    ({rust_str(s)}, &{ids}),")
    print("];")

    print(f"// Embedding dimensions {DIMS} from Python onnxruntime {ort.__version__}.")
    print(f"const EMBED_DIMS: [usize; {len(DIMS)}] = {DIMS};")
    print(f"const EMBED_REFERENCE: [(&str, [f32; {len(DIMS)}]); {len(EMBED_STRINGS)}] = [")
    for s in EMBED_STRINGS:
        emb = embed(tok, sess, s)
        vals = ", ".join(f"{emb[d]:.7f}" for d in DIMS)
        print(f"    ({rust_str(s)}, [{vals}]),")
    print("];")


def embed(tok: Tokenizer, sess: ort.InferenceSession, text: str) -> np.ndarray:
    enc = tok.encode(text)
    ids = np.array([enc.ids], dtype=np.int64)
    mask = np.array([enc.attention_mask], dtype=np.int64)
    feeds = {"input_ids": ids, "attention_mask": mask, "token_type_ids": np.zeros_like(ids)}
    feeds = {i.name: feeds[i.name] for i in sess.get_inputs()}
    hidden = sess.run(["last_hidden_state"], feeds)[0]  # [1, seq, 384]
    m = mask[..., None].astype(np.float32)
    pooled = (hidden * m).sum(axis=1) / np.clip(m.sum(axis=1), 1e-9, None)
    pooled = pooled / np.clip(np.linalg.norm(pooled, axis=1, keepdims=True), 1e-12, None)
    return pooled[0]


def rust_str(s: str) -> str:
    return '"' + s.replace("\\", "\\\\").replace('"', '\\"') + '"'


if __name__ == "__main__":
    main()

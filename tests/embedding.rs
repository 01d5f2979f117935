//! The text-embedding model (src/models): tokenizer against Hugging Face `tokenizers`,
//! embeddings against Python onnxruntime, and the Object Locator's ranking.
//!
//! Needs `bash scripts/setup_models.sh` (scripts/test.sh runs it): the tests are `#[ignore]`d
//! (plain `cargo test` is hermetic) and, run with `--include-ignored`, fail saying so when the
//! files are absent.
//! The reference constants come from `scripts/embedding_reference.py`.

use std::sync::OnceLock;

use flexvln::models::embedding::{cosine, rank, EmbedderOptions, TextEmbedder};
use flexvln::models::wordpiece::WordPiece;

// Token ids from Hugging Face tokenizers 0.23.3.
const TOKEN_IDS: &[(&str, &[i64])] = &[
    ("toilet paper", &[101, 11848, 3259, 102]),
    (
        "Bath cabinet, toilet#paper!",
        &[101, 7198, 5239, 1010, 11848, 1001, 3259, 999, 102],
    ),
    (
        "Go to the café and find the naïve Zürich-style lamp.",
        &[
            101, 2175, 2000, 1996, 7668, 1998, 2424, 1996, 15743, 10204, 1011, 2806, 10437, 1012, 102,
        ],
    ),
    (
        "The unaffable 中文 word antidisestablishmentarianism?",
        &[
            101, 1996, 14477, 20961, 3468, 1746, 1861, 2773, 3424, 10521, 4355, 7875, 13602, 3672, 12199, 2964, 1029,
            102,
        ],
    ),
    ("", &[101, 102]),
];
// Embedding dimensions [0, 1, 2, 100, 200, 383] from Python onnxruntime 1.31.1.
const EMBED_DIMS: [usize; 6] = [0, 1, 2, 100, 200, 383];
const EMBED_REFERENCE: [(&str, [f32; 6]); 3] = [
    (
        "toilet paper",
        [-0.0673998, 0.0611201, 0.0231088, -0.0607443, -0.0047747, 0.0686516],
    ),
    (
        "Walk into the bathroom and find the bath cabinet.",
        [0.0627475, -0.0649074, 0.0338372, -0.0327949, 0.0336067, -0.0378467],
    ),
    (
        "kitchen counter",
        [-0.0642571, -0.0089349, -0.0675561, -0.0146865, 0.0652424, 0.0191054],
    ),
];

/// The model files and ONNX Runtime: fails saying how to install them when absent.
fn models_present(_test: &str) -> bool {
    let dir = TextEmbedder::default_dir();
    let missing: Vec<_> = ["model.onnx", "tokenizer.json"]
        .iter()
        .map(|f| dir.join(f))
        .filter(|p| !p.is_file())
        .collect();
    assert!(
        missing.is_empty(),
        "model files missing: {missing:?}. Run `bash scripts/setup_models.sh` (or set FLEXVLN_MODELS)"
    );
    crate::support::ort_ready();
    true
}

/// The embedder, loaded once for all tests.
fn embedder(test: &str) -> Option<&'static TextEmbedder> {
    static EMBEDDER: OnceLock<TextEmbedder> = OnceLock::new();
    if !models_present(test) {
        return None;
    }
    Some(EMBEDDER.get_or_init(|| {
        TextEmbedder::load(&TextEmbedder::default_dir()).unwrap_or_else(|e| panic!("loading the embedder: {e}"))
    }))
}

#[ignore = "needs the MiniLM model and ONNX Runtime: run scripts/test.sh"]
#[test]
fn tokenizer_matches_hf_tokenizers() {
    assert!(models_present("tokenizer_matches_hf_tokenizers"));
    let tok = WordPiece::from_file(&TextEmbedder::default_dir().join("tokenizer.json")).unwrap();
    assert_eq!(tok.vocab_size(), 30522);
    assert_eq!(tok.max_len(), 128);
    for (text, want) in TOKEN_IDS {
        assert_eq!(tok.encode(text).ids, *want, "token ids of {text:?}");
    }
    // Hand-checked vocabulary entries.
    assert_eq!(tok.token_id("toilet"), Some(11848));
    assert_eq!(tok.token_id("paper"), Some(3259));
    assert_eq!(tok.token_id("[UNK]"), Some(100));
    // An unknown symbol becomes [UNK]; long input is truncated to 128 with [SEP] last.
    assert_eq!(tok.encode("☃").ids, vec![101, 100, 102]);
    let long = "sofa ".repeat(300);
    let ids = tok.encode(&long).ids;
    assert_eq!(ids.len(), 128);
    assert_eq!((ids[0], ids[127]), (101, 102));
}

#[ignore = "needs the MiniLM model and ONNX Runtime: run scripts/test.sh"]
#[test]
fn embeddings_are_unit_vectors_of_dim_384() {
    let e = embedder("embeddings_are_unit_vectors_of_dim_384").expect("the embedder");
    assert_eq!(e.dim(), 384);
    let texts = [
        "sofa",
        "toilet paper",
        "",
        "a much longer sentence about the kitchen counter",
    ];
    let vecs = e.embed(&texts).unwrap();
    assert_eq!(vecs.len(), texts.len());
    for (t, v) in texts.iter().zip(&vecs) {
        assert_eq!(v.len(), 384, "{t:?}");
        let norm = v.iter().map(|x| x * x).sum::<f32>().sqrt();
        assert!((norm - 1.0).abs() < 1e-5, "norm of {t:?} is {norm}");
    }
    assert!(e.embed(&[]).unwrap().is_empty());
    // Batching (padding) does not change an embedding.
    let alone = e.embed(&["sofa"]).unwrap().remove(0);
    assert!(cosine(&alone, &vecs[0]) > 0.99999);
    for (a, b) in alone.iter().zip(&vecs[0]) {
        assert!((a - b).abs() < 1e-5);
    }
}

#[ignore = "needs the MiniLM model and ONNX Runtime: run scripts/test.sh"]
#[test]
fn embeddings_match_python_onnxruntime() {
    let e = embedder("embeddings_match_python_onnxruntime").expect("the embedder");
    let texts: Vec<&str> = EMBED_REFERENCE.iter().map(|(t, _)| *t).collect();
    // Once batched (padded to the longest) and once one by one.
    let batched = e.embed(&texts).unwrap();
    for (i, (text, want)) in EMBED_REFERENCE.iter().enumerate() {
        let single = e.embed(&[text]).unwrap().remove(0);
        for (k, &d) in EMBED_DIMS.iter().enumerate() {
            for (how, v) in [("batched", &batched[i]), ("single", &single)] {
                assert!(
                    (v[d] - want[k]).abs() < 1e-4,
                    "{text:?} dim {d} ({how}): rust {} python {}",
                    v[d],
                    want[k]
                );
            }
        }
    }
}

#[ignore = "needs the MiniLM model and ONNX Runtime: run scripts/test.sh"]
#[test]
fn ranking_makes_sense() {
    let e = embedder("ranking_makes_sense").expect("the embedder");
    let candidates = ["sofa", "toilet paper", "kitchen counter"];
    for target in ["toilet paper", "toilet#paper", "the roll of toilet paper"] {
        let ranked = rank(e, target, &candidates).unwrap();
        assert_eq!(ranked.len(), 3);
        assert_eq!(ranked[0].0, 1, "{target:?}: {ranked:?}");
        assert!(ranked.windows(2).all(|w| w[0].1 >= w[1].1), "{ranked:?}");
    }
    let ranked = rank(e, "couch", &candidates).unwrap();
    assert_eq!(ranked[0].0, 0, "couch: {ranked:?}");
    let ranked = rank(e, "toilet paper", &["toilet paper"]).unwrap();
    assert!((ranked[0].1 - 1.0).abs() < 1e-5);
    assert!(rank(e, "sofa", &[]).unwrap().is_empty());
    // Matterport-style object names at a bathroom viewpoint.
    let objects = ["bath cabinet", "towel", "mirror", "toilet", "sink", "shower curtain"];
    let ranked = rank(e, "hand towel", &objects).unwrap();
    assert_eq!(objects[ranked[0].0], "towel", "{ranked:?}");
}

#[ignore = "needs the MiniLM model and ONNX Runtime: run scripts/test.sh"]
#[test]
fn a_texts_vector_never_depends_on_what_else_was_ranked_or_cached_first() {
    use flexvln::models::embedding::{rank_cached, EmbeddingCache};
    let e = embedder("a_texts_vector_never_depends_on_what_else_was_ranked_or_cached_first").expect("the embedder");
    // Names of different token lengths, so that a padded batch would change their vectors.
    let objects = [
        "bath cabinet",
        "towel",
        "mirror",
        "toilet paper holder",
        "sink",
        "towel",
    ];
    let fresh = rank(e, "hand towel", &objects).unwrap();
    // Equal names give bit-equal scores, kept in the candidates' order.
    let towels: Vec<_> = fresh.iter().filter(|(i, _)| objects[*i] == "towel").collect();
    assert_eq!(towels[0].1.to_bits(), towels[1].1.to_bits());
    assert!(towels[0].0 < towels[1].0);
    // One cache, filled by other episodes in two different orders: the same bits.
    for warm in [
        &["sink", "a long kitchen counter by the window"][..],
        &["mirror", "toilet", "hand towel"][..],
    ] {
        let mut cache = EmbeddingCache::new(1000);
        rank_cached(e, &mut cache, "the sofa", warm).unwrap();
        let cached = rank_cached(e, &mut cache, "hand towel", &objects).unwrap();
        let bits = |r: &[(usize, f32)]| r.iter().map(|(i, s)| (*i, s.to_bits())).collect::<Vec<_>>();
        assert_eq!(bits(&cached), bits(&fresh), "warmed with {warm:?}");
        // Each distinct text embedded once.
        let again = cache.misses();
        rank_cached(e, &mut cache, "hand towel", &objects).unwrap();
        assert_eq!(cache.misses(), again, "a second ask embeds nothing");
    }
    // Full, it starts again: still the same bits.
    let mut tiny = EmbeddingCache::new(2);
    let r = rank_cached(e, &mut tiny, "hand towel", &objects).unwrap();
    assert_eq!(r, fresh);
    assert!(tiny.len() <= 2);
}

#[ignore = "needs the MiniLM model and ONNX Runtime: run scripts/test.sh"]
#[test]
fn embedder_is_send_and_sync_and_threads_are_configurable() {
    fn assert_send_sync<T: Send + Sync>() {}
    assert_send_sync::<TextEmbedder>();
    let shared = embedder("embedder_is_send_and_sync_and_threads_are_configurable").expect("the embedder");
    let two = TextEmbedder::load_with(
        &TextEmbedder::default_dir(),
        &EmbedderOptions {
            intra_threads: 2,
            ..Default::default()
        },
    )
    .unwrap();
    let a = shared.embed(&["bath cabinet"]).unwrap().remove(0);
    let b = two.embed(&["bath cabinet"]).unwrap().remove(0);
    assert!(cosine(&a, &b) > 0.99999);
    // Several threads share one embedder.
    std::thread::scope(|s| {
        for _ in 0..3 {
            s.spawn(|| {
                let v = shared.embed(&["bath cabinet"]).unwrap().remove(0);
                assert!(cosine(&a, &v) > 0.99999);
            });
        }
    });
}

#[test]
fn missing_model_dir_says_to_run_setup() {
    let dir = tempfile::tempdir().unwrap();
    let msg = TextEmbedder::load(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("model.onnx") && msg.contains("bash scripts/setup_models.sh"),
        "{msg}"
    );
    std::fs::write(dir.path().join("model.onnx"), b"").unwrap();
    let msg = TextEmbedder::load(dir.path()).unwrap_err().to_string();
    assert!(
        msg.contains("tokenizer.json") && msg.contains("bash scripts/setup_models.sh"),
        "{msg}"
    );
}

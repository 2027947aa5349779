//! Instruction features z(x): the `InstructionEncoder` trait, the reference's bag-of-words, signed
//! feature hashing, and a per-instruction cache. The MiniLM sentence encoder lives in `minilm`,
//! built with the `minilm` feature only (it brings candle and HF tokenizers, the heaviest
//! dependencies of the workspace, which the service and the wheel do not otherwise need).

use crate::error::{CoreError, Result};
use serde::{Deserialize, Serialize};
use std::collections::HashMap;
use std::path::Path;
use std::sync::{Arc, RwLock};

/// Frozen instruction features z(x), one f32 vector per instruction string.
pub type InstructionFeatures = Arc<[f32]>;

/// Turns an instruction into z(x). Implementations are deterministic and thread-safe.
pub trait InstructionEncoder: Send + Sync {
    /// Stable id recorded in checkpoints (`bow`, `hash`, `minilm`).
    fn id(&self) -> &'static str;
    fn dim(&self) -> usize;
    fn encode(&self, text: &str) -> Result<Vec<f32>>;
    /// Everything needed to rebuild this encoder from a checkpoint.
    fn spec(&self) -> EncoderSpec;
}

/// Serialisable description of an encoder (the `encoder` object of `calibrator.json`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "id", rename_all = "snake_case")]
pub enum EncoderSpec {
    /// Binary bag-of-words over a first-seen vocabulary (index = position in the list).
    Bow { vocabulary: Vec<String> },
    /// Signed hashing of unigrams and bigrams into `dim` buckets, L2-normalised.
    Hash { dim: usize },
    /// A sentence encoder (all-MiniLM-L6-v2), mean pooling + L2 norm.
    Minilm { model: String, dim: usize },
}

pub const ENCODER_IDS: &str = "bow, hash, minilm";

impl EncoderSpec {
    pub fn id(&self) -> &'static str {
        match self {
            EncoderSpec::Bow { .. } => "bow",
            EncoderSpec::Hash { .. } => "hash",
            EncoderSpec::Minilm { .. } => "minilm",
        }
    }

    pub fn dim(&self) -> usize {
        match self {
            EncoderSpec::Bow { vocabulary } => vocabulary.len(),
            EncoderSpec::Hash { dim } | EncoderSpec::Minilm { dim, .. } => *dim,
        }
    }

    /// Builds the encoder. `minilm_dir` overrides where the MiniLM files are found
    /// (see `minilm::resolve_model_dir` for the search order).
    pub fn build(&self, minilm_dir: Option<&Path>) -> Result<Arc<dyn InstructionEncoder>> {
        Ok(match self {
            EncoderSpec::Bow { vocabulary } => {
                Arc::new(BowEncoder::from_vocabulary(vocabulary.clone())?)
            }
            EncoderSpec::Hash { dim } => Arc::new(HashEncoder::new(*dim)?),
            EncoderSpec::Minilm { model, dim } => {
                let enc = minilm_encoder(minilm_dir)?;
                if enc.spec() != *self {
                    return Err(CoreError::Mismatch {
                        what: "encoder model",
                        checkpoint: format!("{model} ({dim}-d)"),
                        request: format!("{MINILM_MODEL_ID} ({}-d)", enc.dim()),
                    });
                }
                enc
            }
        })
    }
}

#[cfg(feature = "minilm")]
pub mod minilm;

/// The sentence encoder a `minilm` checkpoint names.
pub const MINILM_MODEL_ID: &str = "sentence-transformers/all-MiniLM-L6-v2";

/// The all-MiniLM-L6-v2 encoder from `dir` (see `minilm::resolve_model_dir` for the search order).
#[cfg(feature = "minilm")]
pub fn minilm_encoder(dir: Option<&Path>) -> Result<Arc<dyn InstructionEncoder>> {
    Ok(Arc::new(minilm::MiniLmEncoder::load(dir)?))
}

/// What a build without the `minilm` feature answers when a checkpoint or a training run asks for
/// MiniLM: which encoders it has and how to get one with MiniLM.
pub const NO_MINILM: &str = "this build has no MiniLM encoder (bas-core's `minilm` feature, off in \
     the bas_py wheel by default: `maturin build --features minilm`); it has bow and hash";

/// Without the `minilm` feature: a refusal naming the feature (`NO_MINILM`).
#[cfg(not(feature = "minilm"))]
pub fn minilm_encoder(_dir: Option<&Path>) -> Result<Arc<dyn InstructionEncoder>> {
    Err(CoreError::Encoder { encoder: "minilm".into(), message: NO_MINILM.into() })
}

/// The reference tokenizer: maximal runs of `[a-z0-9]` in the lower-cased text.
pub fn tokenize(text: &str) -> Vec<String> {
    let lower = text.to_lowercase();
    lower
        .split(|c: char| !(c.is_ascii_lowercase() || c.is_ascii_digit()))
        .filter(|t| !t.is_empty())
        .map(str::to_string)
        .collect()
}

/// Binary bag-of-words, exactly the reference's: unknown tokens dropped, repeats give 1.0.
#[derive(Clone, Debug)]
pub struct BowEncoder {
    vocabulary: Vec<String>,
    index: HashMap<String, usize>,
}

impl BowEncoder {
    pub fn from_vocabulary(vocabulary: Vec<String>) -> Result<Self> {
        let mut index = HashMap::with_capacity(vocabulary.len());
        for (i, t) in vocabulary.iter().enumerate() {
            if index.insert(t.clone(), i).is_some() {
                return Err(CoreError::Config(format!("bow vocabulary lists `{t}` twice")));
            }
        }
        if vocabulary.is_empty() {
            return Err(CoreError::Config("bow vocabulary is empty".into()));
        }
        Ok(Self { vocabulary, index })
    }

    /// First-seen vocabulary over the texts in the order given (the reference walks the TRAIN
    /// records, clean then control then break instruction of each).
    pub fn fit<'a>(texts: impl IntoIterator<Item = &'a str>) -> Result<Self> {
        let mut vocabulary = Vec::new();
        let mut seen = std::collections::HashSet::new();
        for text in texts {
            for tok in tokenize(text) {
                if seen.insert(tok.clone()) {
                    vocabulary.push(tok);
                }
            }
        }
        Self::from_vocabulary(vocabulary)
    }

    /// Token -> index map as the reference's `vocab.json` holds it.
    pub fn from_token_map(map: &HashMap<String, usize>) -> Result<Self> {
        let mut vocabulary = vec![None; map.len()];
        for (tok, &i) in map {
            match vocabulary.get_mut(i) {
                Some(slot @ None) => *slot = Some(tok.clone()),
                _ => {
                    return Err(CoreError::Config(format!(
                        "vocab index {i} of `{tok}` is out of range 0..{} or used twice",
                        map.len()
                    )));
                }
            }
        }
        Self::from_vocabulary(vocabulary.into_iter().map(Option::unwrap).collect())
    }

    pub fn vocabulary(&self) -> &[String] {
        &self.vocabulary
    }
}

impl InstructionEncoder for BowEncoder {
    fn id(&self) -> &'static str {
        "bow"
    }
    fn dim(&self) -> usize {
        self.vocabulary.len()
    }
    fn encode(&self, text: &str) -> Result<Vec<f32>> {
        let mut z = vec![0.0; self.vocabulary.len()];
        for tok in tokenize(text) {
            if let Some(&i) = self.index.get(&tok) {
                z[i] = 1.0;
            }
        }
        Ok(z)
    }
    fn spec(&self) -> EncoderSpec {
        EncoderSpec::Bow { vocabulary: self.vocabulary.clone() }
    }
}

/// Signed feature hashing (Weinberger et al. 2009) of word unigrams and bigrams: no vocabulary,
/// so words never seen in training still move z. Bucket and sign come from 64-bit FNV-1a of the
/// n-gram (stable across platforms and releases); the vector is L2-normalised so z has the same
/// scale for short and long instructions.
#[derive(Clone, Debug)]
pub struct HashEncoder {
    dim: usize,
}

pub const DEFAULT_HASH_DIM: usize = 256;

impl HashEncoder {
    pub fn new(dim: usize) -> Result<Self> {
        if !(2..=1 << 20).contains(&dim) {
            return Err(CoreError::Config(format!("hash encoder dim {dim}: expected 2..=1048576")));
        }
        Ok(Self { dim })
    }
}

fn fnv1a64(bytes: &[u8]) -> u64 {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for &b in bytes {
        h ^= u64::from(b);
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    }
    h
}

impl InstructionEncoder for HashEncoder {
    fn id(&self) -> &'static str {
        "hash"
    }
    fn dim(&self) -> usize {
        self.dim
    }
    fn encode(&self, text: &str) -> Result<Vec<f32>> {
        let toks = tokenize(text);
        let mut z = vec![0.0f32; self.dim];
        let mut add = |gram: &str| {
            let h = fnv1a64(gram.as_bytes());
            // Low bits pick the bucket, the top bit the sign.
            let sign = if h >> 63 == 0 { 1.0 } else { -1.0 };
            z[(h % self.dim as u64) as usize] += sign;
        };
        for t in &toks {
            add(t);
        }
        for w in toks.windows(2) {
            add(&format!("{} {}", w[0], w[1]));
        }
        let norm = z.iter().map(|v| v * v).sum::<f32>().sqrt();
        if norm > 0.0 {
            z.iter_mut().for_each(|v| *v /= norm);
        }
        Ok(z)
    }
    fn spec(&self) -> EncoderSpec {
        EncoderSpec::Hash { dim: self.dim }
    }
}

/// An encoder with a per-instruction-string cache: a deployment repeats a handful of
/// instructions, so after the first chunk z(x) costs one hash-map lookup. The cache is bounded in
/// bytes (instructions come from the network through the proxy): texts over `MAX_CACHED_TEXT`
/// bytes are encoded every time and never kept, and the cache is cleared when keeping one more
/// entry would pass `CACHE_BYTES` or `CACHE_ENTRIES`.
pub struct CachedEncoder {
    encoder: Arc<dyn InstructionEncoder>,
    cache: RwLock<Cache>,
}

#[derive(Default)]
struct Cache {
    map: HashMap<String, InstructionFeatures>,
    bytes: usize,
}

/// Longest instruction kept in the cache, bytes (LIBERO's are under 100).
pub const MAX_CACHED_TEXT: usize = 4096;
/// Most bytes the cache holds (texts, features and a per-entry overhead).
pub const CACHE_BYTES: usize = 16 << 20;
/// Most distinct instructions the cache holds.
pub const CACHE_ENTRIES: usize = 4096;

/// What one entry costs: its text, its features and the map's own bookkeeping (approximate).
fn entry_bytes(text: &str, z: &[f32]) -> usize {
    text.len() + std::mem::size_of_val(z) + 96
}

impl CachedEncoder {
    pub fn new(encoder: Arc<dyn InstructionEncoder>) -> Self {
        Self { encoder, cache: RwLock::new(Cache::default()) }
    }

    pub fn encoder(&self) -> &Arc<dyn InstructionEncoder> {
        &self.encoder
    }

    pub fn features(&self, text: &str) -> Result<InstructionFeatures> {
        if let Some(z) = self.cache.read().unwrap_or_else(|e| e.into_inner()).map.get(text) {
            return Ok(z.clone());
        }
        let z: InstructionFeatures = self.encoder.encode(text)?.into();
        if text.len() <= MAX_CACHED_TEXT {
            let cost = entry_bytes(text, &z);
            let mut cache = self.cache.write().unwrap_or_else(|e| e.into_inner());
            if cache.map.len() >= CACHE_ENTRIES || cache.bytes + cost > CACHE_BYTES {
                cache.map.clear();
                cache.bytes = 0;
            }
            if cache.map.insert(text.to_string(), z.clone()).is_none() {
                cache.bytes += cost;
            }
        }
        Ok(z)
    }

    /// Bytes the cache holds now (by `entry_bytes`).
    pub fn cached_bytes(&self) -> usize {
        self.cache.read().unwrap_or_else(|e| e.into_inner()).bytes
    }

    pub fn cached(&self) -> usize {
        self.cache.read().unwrap_or_else(|e| e.into_inner()).map.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_cache_is_bounded_in_bytes_not_only_entries() {
        // 1,300 distinct 1 MB instructions took the server from 14 to 631 MB.
        let c = CachedEncoder::new(Arc::new(HashEncoder::new(64).unwrap()));
        let long = "a".repeat(1 << 20);
        for k in 0..40 {
            c.features(&format!("{long} {k}")).unwrap();
        }
        assert_eq!(
            (c.cached(), c.cached_bytes()),
            (0, 0),
            "megabyte instructions are encoded, not kept"
        );
        let word = "w".repeat(MAX_CACHED_TEXT - 8);
        for k in 0..8000 {
            c.features(&format!("{word} {k:06}")).unwrap();
            assert!(c.cached_bytes() <= CACHE_BYTES && c.cached() <= CACHE_ENTRIES);
        }
        assert!(c.cached() > 0);
        // A repeated short instruction stays cached and gives the same features.
        let a = c.features("pick up the milk").unwrap();
        assert!(Arc::ptr_eq(&a, &c.features("pick up the milk").unwrap()));
    }

    #[test]
    fn tokenizer_matches_reference_rule() {
        assert_eq!(
            tokenize("Pick up the BBQ sauce, and place it in basket_2!"),
            ["pick", "up", "the", "bbq", "sauce", "and", "place", "it", "in", "basket", "2"]
        );
        assert!(tokenize("  ,,, ").is_empty());
    }

    #[test]
    fn bow_is_first_seen_binary_presence() {
        let bow = BowEncoder::fit(["put the red mug", "put the mug on the tray"]).unwrap();
        assert_eq!(bow.vocabulary(), ["put", "the", "red", "mug", "on", "tray"]);
        // Repeats give 1.0, unknown tokens are dropped.
        assert_eq!(bow.encode("the the tray zebra").unwrap(), [0.0, 1.0, 0.0, 0.0, 0.0, 1.0]);
    }

    #[test]
    fn bow_token_map_round_trip_and_errors() {
        let map: HashMap<String, usize> = [("b".to_string(), 1), ("a".to_string(), 0)].into();
        assert_eq!(BowEncoder::from_token_map(&map).unwrap().vocabulary(), ["a", "b"]);
        let bad: HashMap<String, usize> = [("b".to_string(), 5)].into();
        assert!(BowEncoder::from_token_map(&bad).unwrap_err().to_string().contains("out of range"));
    }

    #[test]
    fn hash_counts_unseen_words_and_bigrams() {
        let h = HashEncoder::new(256).unwrap();
        let a = h.encode("pick up the milk").unwrap();
        let b = h.encode("pick up the zyzzyva").unwrap();
        let c = h.encode("the milk pick up").unwrap();
        assert!((a.iter().map(|v| v * v).sum::<f32>() - 1.0).abs() < 1e-6);
        assert_ne!(a, b, "an unseen word must change z");
        assert_ne!(a, c, "word order changes the bigrams");
        assert_eq!(a, h.encode("Pick up THE milk.").unwrap());
        assert!(HashEncoder::new(1).is_err());
    }

    #[test]
    fn cache_returns_the_same_vector() {
        let enc = CachedEncoder::new(Arc::new(HashEncoder::new(64).unwrap()));
        let a = enc.features("open the drawer").unwrap();
        let b = enc.features("open the drawer").unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(enc.cached(), 1);
    }

    #[test]
    fn spec_round_trips_through_json() {
        let spec = EncoderSpec::Hash { dim: 128 };
        let json = serde_json::to_string(&spec).unwrap();
        assert_eq!(json, r#"{"id":"hash","dim":128}"#);
        assert_eq!(serde_json::from_str::<EncoderSpec>(&json).unwrap(), spec);
        assert!(serde_json::from_str::<EncoderSpec>(r#"{"id":"glove"}"#).is_err());
    }
}

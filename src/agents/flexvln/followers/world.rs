//! What a trained follower knows about every viewpoint, precomputed per scan: the tokens of
//! the objects annotated within 3 m (REVERIE `BBoxes.json`), the same objects binned by the
//! 12 discrete headings they are seen at, and the viewpoint's house region with the object
//! words of that region (CVDN's `house_region_to_panorama.json` / `house_obj_regions.json`,
//! unlabelled region ids for all 90 scans).

use std::collections::{BTreeMap, HashMap};
use std::path::Path;
use std::sync::Arc;

use super::text::tokens;
use crate::benchmark::objects::ObjectIndex;
use crate::benchmark::DatasetError;
use crate::datadir::DataRoot;
use crate::env::{NavGraph, NodeIx};

/// One viewpoint as the features see it.
#[derive(Debug, Clone, Default)]
pub struct Place {
    /// Tokens of the object names annotated here (deduplicated).
    pub objects: Vec<String>,
    /// Object tokens by the discrete heading (0–11, 30° each) they are visible at.
    pub by_heading: [Vec<String>; 12],
    /// The house region, if the viewpoint is covered.
    pub region: Option<u32>,
    /// Tokens of the object words of the region.
    pub region_words: Vec<String>,
}

/// Places of every node of one scan, indexed by [`NodeIx`].
#[derive(Debug, Default)]
pub struct ScanPlaces {
    places: Vec<Place>,
}

impl ScanPlaces {
    pub fn get(&self, ix: NodeIx) -> &Place {
        static EMPTY: std::sync::OnceLock<Place> = std::sync::OnceLock::new();
        self.places
            .get(ix as usize)
            .unwrap_or_else(|| EMPTY.get_or_init(Place::default))
    }
}

/// House regions: viewpoint → region id, region → object words.
#[derive(Debug, Default)]
pub struct RegionIndex {
    region_of: HashMap<(String, String), u32>,
    words: HashMap<(String, u32), Vec<String>>,
}

impl RegionIndex {
    /// Load both CVDN resource files under `<data>/mp3d_meta/cvdn_resources/`.
    pub fn load(root: &DataRoot) -> Result<RegionIndex, DatasetError> {
        let dir = root.path().join("mp3d_meta").join("cvdn_resources");
        let pano_path = dir.join("house_region_to_panorama.json");
        let words_path = dir.join("house_obj_regions.json");
        let panos: BTreeMap<String, BTreeMap<String, Vec<String>>> = read_json(&pano_path)?;
        let words: BTreeMap<String, BTreeMap<String, Vec<String>>> = read_json(&words_path)?;
        let mut index = RegionIndex::default();
        for (scan, regions) in panos {
            for (region, vps) in regions {
                let r: u32 = region.parse().map_err(|_| {
                    DatasetError::invalid(&pano_path, format!("scan {scan}: region `{region}`: expected a number"))
                })?;
                for vp in vps {
                    index.region_of.insert((scan.clone(), vp), r);
                }
            }
        }
        for (scan, by_word) in words {
            for (word, regions) in by_word {
                for region in regions {
                    let r: u32 = region.parse().map_err(|_| {
                        DatasetError::invalid(
                            &words_path,
                            format!("scan {scan}: word `{word}`: region `{region}`: expected a number"),
                        )
                    })?;
                    let list = index.words.entry((scan.clone(), r)).or_default();
                    for t in tokens(&word) {
                        if !list.contains(&t) {
                            list.push(t);
                        }
                    }
                }
            }
        }
        Ok(index)
    }

    pub fn region(&self, scan: &str, vp: &str) -> Option<u32> {
        self.region_of.get(&(scan.to_string(), vp.to_string())).copied()
    }

    pub fn words(&self, scan: &str, region: u32) -> &[String] {
        self.words
            .get(&(scan.to_string(), region))
            .map(Vec::as_slice)
            .unwrap_or(&[])
    }
}

fn read_json<T: serde::de::DeserializeOwned>(path: &Path) -> Result<T, DatasetError> {
    let bytes = std::fs::read(path).map_err(|e| DatasetError::io(path, e.to_string()))?;
    serde_json::from_slice(&bytes)
        .map_err(|e| DatasetError::invalid(path, format!("{e} (expected {{scan: {{key: [strings]}}}})")))
}

/// Everything a trained follower reads besides the instruction: graphs and places.
#[derive(Debug, Default)]
pub struct FollowerWorld {
    places: HashMap<String, ScanPlaces>,
}

impl FollowerWorld {
    /// Precompute the places of every node of every graph.
    pub fn build(
        graphs: &HashMap<String, Arc<NavGraph>>,
        objects: &ObjectIndex,
        regions: &RegionIndex,
    ) -> FollowerWorld {
        let mut places = HashMap::new();
        for (scan, g) in graphs {
            let mut list = Vec::with_capacity(g.len());
            for ix in 0..g.len() as NodeIx {
                let vp = g.id(ix);
                let mut place = Place::default();
                for o in objects.objects_at(scan, vp) {
                    if o.visible_pos.is_empty() {
                        continue;
                    }
                    let toks = tokens(&o.name);
                    for t in &toks {
                        if !place.objects.contains(t) {
                            place.objects.push(t.clone());
                        }
                    }
                    for &v in &o.visible_pos {
                        let bin = &mut place.by_heading[(v % 12) as usize];
                        for t in &toks {
                            if !bin.contains(t) {
                                bin.push(t.clone());
                            }
                        }
                    }
                }
                place.region = regions.region(scan, vp);
                if let Some(r) = place.region {
                    place.region_words = regions.words(scan, r).to_vec();
                }
                list.push(place);
            }
            places.insert(scan.clone(), ScanPlaces { places: list });
        }
        FollowerWorld { places }
    }

    pub fn scan(&self, scan: &str) -> Option<&ScanPlaces> {
        self.places.get(scan)
    }
}

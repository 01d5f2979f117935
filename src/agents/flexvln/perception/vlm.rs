//! Step 1, `vlm` source: the paper's two-round conversation with an MLLM.
//!
//! The four 90° views (front, right, back, left) are rendered from the viewpoint's MP3D
//! skybox images for the agent's heading rounded to a 90° bucket. Round 1 shows them and
//! asks for one sentence per view (`Front: … Right: … Back: … Left: …`); round 2, in the same
//! conversation, asks where the agent stands (`Position: …`). The objects within 3 m come from
//! the annotations. Results are memoised per (scan, viewpoint, heading bucket) and the
//! rendered images are kept for the verifier, which checks a guidance against the image of
//! the chosen direction.

use std::path::Path;
use std::sync::Arc;

use super::annotations::{self, Observation};
use super::precomputed::bucket;
use super::skybox::{encode_jpeg, Skybox};
use crate::agents::flexvln::ask::{Asker, Question, Role, Stop};
use crate::benchmark::objects::ObjectIndex;
use crate::env::geometry::Sector;
use crate::env::{NavGraph, NodeIx};
use crate::llm::structured::ReplySchema;
use crate::llm::{Message, Part};
use crate::prompts::{PromptError, PromptSet};

/// A perceived viewpoint: the observation and the four JPEG views it was made from.
#[derive(Debug, Clone)]
pub struct VlmView {
    pub observation: Observation,
    /// Front, right, back, left.
    pub images: [Arc<Vec<u8>>; 4],
}

/// Parse round 1: one line per view.
pub fn parse_descriptions(reply: &str) -> Result<[String; 4], String> {
    let mut out: [Option<String>; 4] = Default::default();
    for line in reply.lines() {
        let l = line.trim().trim_matches('*').trim();
        for s in Sector::ALL {
            let name = s.name();
            if l.len() > name.len() && l[..name.len()].eq_ignore_ascii_case(name) {
                let rest = l[name.len()..]
                    .trim_start_matches(|c: char| c == '*' || c == ':' || c.is_whitespace())
                    .trim();
                if !rest.is_empty() && l[name.len()..].trim_start_matches('*').starts_with(':') {
                    out[s as usize] = Some(rest.trim_end_matches('.').to_string());
                }
            }
        }
    }
    let missing: Vec<&str> = Sector::ALL
        .iter()
        .filter(|s| out[**s as usize].is_none())
        .map(|s| s.name())
        .collect();
    if !missing.is_empty() {
        return Err(format!(
            "expected the lines `Front: …`, `Right: …`, `Back: …`, `Left: …`; missing: {}",
            missing.join(", ")
        ));
    }
    Ok(out.map(|o| o.unwrap_or_default()))
}

/// Round 1: the four views, one sentence each.
#[derive(Debug, Clone)]
pub struct Describe;

/// Round 2, in the same conversation: where the agent stands.
#[derive(Debug, Clone)]
pub struct Locate;

/// The hash of every prompt of the conversation (both rounds' requests carry it).
const PROMPTS: [&str; 3] = [
    "perception/describe_system",
    "perception/describe_user",
    "perception/locate_user",
];

impl Role for Describe {
    const NAME: &'static str = "perception";
    /// The rendered views: front, right, back, left.
    type Input<'a> = &'a [Arc<Vec<u8>>; 4];
    /// The four descriptions, and the reply they came from (round 2 continues it).
    type Output = ([String; 4], String);

    fn question(&self, p: &PromptSet, _: bool, images: &[Arc<Vec<u8>>; 4]) -> Result<Question, PromptError> {
        let mut content = vec![Part::Text(p.get("perception/describe_user")?.text.trim().to_string())];
        for (s, img) in Sector::ALL.iter().zip(images) {
            content.push(Part::Text(format!("{}:", s.name())));
            content.push(Part::Image {
                mime: "image/jpeg".into(),
                data: img.clone(),
            });
        }
        Ok(Question {
            messages: vec![
                Message::system(p.get("perception/describe_system")?.text.clone()),
                Message {
                    role: "user".into(),
                    content,
                },
            ],
            prompt_hash: p.hash_of(&PROMPTS)?,
            sample_index: 0,
        })
    }

    fn schema(&self) -> Option<ReplySchema> {
        None
    }

    fn parse(&self, reply: &str) -> Result<([String; 4], String), String> {
        parse_descriptions(reply).map(|d| (d, reply.to_string()))
    }

    fn max_reasks(&self) -> u32 {
        1
    }
}

impl Role for Locate {
    const NAME: &'static str = "perception";
    /// The views and round 1's reply.
    type Input<'a> = (&'a [Arc<Vec<u8>>; 4], &'a str);
    type Output = String;

    fn question(&self, p: &PromptSet, s: bool, (images, reply): Self::Input<'_>) -> Result<Question, PromptError> {
        let mut q = Describe.question(p, s, images)?;
        q.messages.push(Message::assistant(reply.to_string()));
        q.messages
            .push(Message::user(p.get("perception/locate_user")?.text.trim().to_string()));
        Ok(q)
    }

    fn schema(&self) -> Option<ReplySchema> {
        None
    }

    fn parse(&self, reply: &str) -> Result<String, String> {
        super::position::parse(reply)
    }

    fn max_reasks(&self) -> u32 {
        1
    }
}

/// Perceive `ix` for an agent facing `heading` (rounded to its bucket): render the views
/// from the skybox under `images_root`, ask both rounds, add the annotated objects.
pub async fn perceive(
    ask: &Asker,
    images_root: &Path,
    image_size: u32,
    objects: &ObjectIndex,
    graph: &NavGraph,
    ix: NodeIx,
    heading: f64,
) -> Result<VlmView, Stop> {
    let b = f64::from(bucket(heading)).to_radians();
    let vp = graph.id(ix);
    let dir = images_root.join(graph.scan()).join("matterport_skybox_images");
    let sky = Skybox::load(&dir, vp)?;
    let views = sky.four_views(b, image_size);
    let images: [Arc<Vec<u8>>; 4] = views.map(|v| Arc::new(encode_jpeg(&v, 85)));
    let (descriptions, reply) = ask.ask(&Describe, &images).await?;
    let position = ask.ask(&Locate, (&images, reply.as_str())).await?;
    let mut obs = annotations::from_annotations(graph, ix, b, objects.objects_at(graph.scan(), vp), Some(position));
    for (v, d) in obs.views.iter_mut().zip(descriptions) {
        v.scene = Some(d);
    }
    Ok(VlmView {
        observation: obs,
        images,
    })
}

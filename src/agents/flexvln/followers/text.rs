//! Instruction text as the trained followers read it: tokens, clauses, the directions a
//! clause asks for, and the rooms it names.
//!
//! Everything here is deterministic and shared by training-data extraction and inference,
//! so a model sees exactly the features it was trained on.

use crate::env::MoveDirection;

/// Lower-case alphanumeric tokens, each reduced by [`stem`].
pub fn tokens(text: &str) -> Vec<String> {
    text.split(|c: char| !c.is_ascii_alphanumeric())
        .filter(|w| !w.is_empty())
        .map(|w| stem(&w.to_ascii_lowercase()))
        .collect()
}

/// A light stemmer: plural `-s`/`-es` and a few spelling variants, so `stairs`/`stair`,
/// `doors`/`door`, `couches`/`couch` meet. (A real stemmer would also fold verbs; the
/// features only need object and room nouns to meet.)
pub fn stem(w: &str) -> String {
    let w = match w {
        "sofa" => "couch",
        "staircase" | "stairway" | "steps" | "step" => "stair",
        "fridge" => "refrigerator",
        "tv" | "television" => "tv",
        "rug" => "carpet",
        "doorway" | "doorframe" => "door",
        "hall" => "hallway",
        "bath" => "bathroom",
        "toilet" => "toilet",
        other => other,
    };
    if w.len() > 4 && (w.ends_with("ches") || w.ends_with("shes") || w.ends_with("sses") || w.ends_with("xes")) {
        return w[..w.len() - 2].to_string();
    }
    if w.len() > 3 && w.ends_with('s') && !w.ends_with("ss") && !w.ends_with("us") && !w.ends_with("is") {
        return w[..w.len() - 1].to_string();
    }
    w.to_string()
}

/// Function words: they carry nothing for a bag of words (the vocabulary leaves them out;
/// feature version 1 spent its most frequent slots on "the", "and", "to", "of").
pub fn is_function_word(w: &str) -> bool {
    matches!(
        w,
        "the"
            | "a"
            | "an"
            | "and"
            | "to"
            | "of"
            | "on"
            | "in"
            | "at"
            | "your"
            | "you"
            | "then"
            | "with"
            | "by"
            | "it"
            | "is"
            | "that"
            | "from"
            | "for"
            | "this"
            | "there"
            | "will"
            | "be"
            | "are"
            | "its"
            | "as"
            | "so"
            | "which"
            | "should"
            | "if"
            | "or"
            | "i"
    )
}

/// Words too common to say anything about a place.
pub fn is_stopword(w: &str) -> bool {
    matches!(
        w,
        "the"
            | "a"
            | "an"
            | "and"
            | "to"
            | "of"
            | "on"
            | "in"
            | "into"
            | "at"
            | "your"
            | "you"
            | "then"
            | "with"
            | "by"
            | "it"
            | "is"
            | "that"
            | "from"
            | "for"
            | "go"
            | "walk"
            | "turn"
            | "left"
            | "right"
            | "stop"
            | "wait"
            | "toward"
            | "towards"
            | "there"
            | "this"
            | "up"
            | "down"
            | "through"
            | "past"
            | "until"
            | "near"
            | "next"
            | "front"
            | "room"
            | "area"
            | "way"
            | "side"
            | "straight"
            | "forward"
            | "around"
            | "head"
            | "continue"
            | "take"
            | "enter"
            | "exit"
            | "out"
            | "just"
            | "once"
            | "reach"
            | "will"
            | "be"
            | "see"
            | "get"
            | "make"
            | "keep"
            | "between"
            | "across"
            | "before"
            | "after"
            | "other"
            | "where"
            | "when"
            | "end"
            | "first"
            | "second"
            | "one"
            | "two"
            | "three"
            | "all"
            | "along"
            | "move"
            | "proceed"
            | "pass"
            | "last"
            | "are"
            | "its"
            | "let"
            | "should"
            | "stand"
            | "inside"
            | "outside"
    )
}

/// Split an instruction into clauses: sentences, then `,`/`;`, then the connectives
/// "and then", "then", "and" where what follows starts a new action.
///
/// Feature version 2: every occurrence of a connective is tried ("past the table and chairs
/// and turn left" splits at the second " and "), and a clause that starts with a connective
/// ("..., then wait") loses it. (Version 1 tried only the first occurrence of each
/// connective in a piece, and kept a leading "then".) Changing this changes the features:
/// bump `FEATURE_VERSION` and retrain.
pub fn clauses(text: &str) -> Vec<String> {
    let lower = text.to_ascii_lowercase();
    clause_spans(text)
        .into_iter()
        .map(|(a, b)| lower[a..b].to_string())
        .collect()
}

/// The clauses of [`clauses`] as byte ranges of `text` (trimmed, connectives left out), so
/// that a caller can cut the original text at clause boundaries.
pub fn clause_spans(text: &str) -> Vec<(usize, usize)> {
    // ASCII lower-casing keeps every byte offset.
    let lower = text.to_ascii_lowercase();
    let mut out = Vec::new();
    let mut piece_start = 0usize;
    for piece in lower.split(['.', ',', ';', '!', '?', '\n']) {
        let base = piece_start;
        piece_start += piece.len() + 1;
        let mut at = 0usize; // offset of the rest within the piece
        loop {
            let rest = &piece[at..];
            let cut = [" and then ", " then ", " and "]
                .iter()
                .flat_map(|c| rest.match_indices(c).map(move |(i, _)| (i, c.len())))
                .filter(|&(i, n)| starts_action(&rest[i + n..]))
                .min_by_key(|&(i, _)| i);
            let (head_end, next) = match cut {
                Some((i, n)) => (at + i, Some(at + i + n)),
                None => (piece.len(), None),
            };
            if let Some(span) = trimmed(piece, at, head_end) {
                out.push((base + span.0, base + span.1));
            }
            match next {
                Some(n) => at = n,
                None => break,
            }
        }
    }
    out
}

/// `piece[a..b]` without surrounding blanks and a leading connective, if anything is left.
fn trimmed(piece: &str, a: usize, b: usize) -> Option<(usize, usize)> {
    let s = &piece[a..b];
    let lead = s.len() - s.trim_start().len();
    let mut a = a + lead;
    let b = a + piece[a..b].trim_end().len();
    for c in ["and then ", "then ", "and "] {
        if piece[a..b].starts_with(c) {
            a += c.len();
            a += piece[a..b].len() - piece[a..b].trim_start().len();
            break;
        }
    }
    piece[a..b]
        .chars()
        .any(|ch| ch.is_ascii_alphanumeric())
        .then_some((a, b))
}

const ACTION_VERBS: [&str; 22] = [
    "go", "walk", "turn", "stop", "wait", "take", "enter", "exit", "head", "continue", "climb", "pass", "make", "move",
    "proceed", "veer", "step", "keep", "follow", "face", "stand", "descend",
];

fn starts_action(s: &str) -> bool {
    let first = s.split_whitespace().next().unwrap_or("");
    ACTION_VERBS.contains(&first)
}

/// The movement classes a clause asks for (several when it names several).
pub fn directions(clause_tokens: &[String]) -> Vec<MoveDirection> {
    let has = |w: &str| clause_tokens.iter().any(|t| t == w);
    let stair_like = has("stair") || has("flight") || has("floor") || has("level");
    let mut out = Vec::new();
    if has("upstair") || has("climb") || has("ascend") || (has("up") && stair_like) {
        out.push(MoveDirection::GoUpstairs);
    }
    if has("downstair") || has("descend") || (has("down") && stair_like) {
        out.push(MoveDirection::GoDownstairs);
    }
    if has("around") || has("180") || has("behind") || has("back") {
        out.push(MoveDirection::TurnAround);
    }
    if has("left") {
        out.push(MoveDirection::TurnLeft);
    }
    if has("right") {
        out.push(MoveDirection::TurnRight);
    }
    if has("straight")
        || has("forward")
        || has("ahead")
        || has("continue")
        || has("through")
        || has("past")
        || has("pass")
    {
        out.push(MoveDirection::GoForward);
    }
    out
}

/// Rooms and the objects that give them away: a room word in an instruction matches a place
/// whose annotated objects (or region words) include one of its cues.
pub const ROOM_CUES: [(&str, &[&str]); 14] = [
    ("bedroom", &["bed", "nightstand", "pillow", "dresser", "headboard"]),
    (
        "bathroom",
        &["toilet", "sink", "shower", "bathtub", "tub", "towel", "bathroom"],
    ),
    (
        "kitchen",
        &[
            "stove",
            "oven",
            "refrigerator",
            "microwave",
            "counter",
            "dishwasher",
            "kitchen",
        ],
    ),
    ("dining", &["dining", "table", "chair", "chandelier"]),
    ("living", &["couch", "tv", "fireplace", "armchair", "coffee", "cushion"]),
    ("lounge", &["couch", "tv", "armchair"]),
    ("office", &["desk", "computer", "monitor", "bookshelf", "office"]),
    ("laundry", &["washer", "dryer", "washing", "laundry"]),
    ("closet", &["clothe", "hanger", "shelf", "closet", "wardrobe"]),
    ("hallway", &["hallway", "corridor"]),
    ("stair", &["stair", "banister", "railing", "stairs"]),
    ("garage", &["car", "garage"]),
    ("patio", &["plant", "outdoor", "umbrella", "patio", "pool"]),
    ("gym", &["exercise", "treadmill", "gym", "weight"]),
];

/// The room words of `tokens` that appear in [`ROOM_CUES`].
pub fn rooms(tokens: &[String]) -> Vec<&'static str> {
    ROOM_CUES
        .iter()
        .filter(|(room, _)| {
            tokens
                .iter()
                .any(|t| t == room || (*room == "bathroom" && t == "restroom"))
        })
        .map(|(r, _)| *r)
        .collect()
}

/// Whether any of `rooms` is cued by `words` (object names or region words, tokenised).
pub fn room_cued(rooms: &[&str], words: &[String]) -> bool {
    rooms.iter().any(|r| {
        ROOM_CUES
            .iter()
            .find(|(name, _)| name == r)
            .is_some_and(|(_, cues)| cues.iter().any(|c| words.iter().any(|w| w == c)))
    })
}

/// How many content words of a clause occur among `words` (0, 1, 2, ...).
pub fn overlap(clause_tokens: &[String], words: &[String]) -> usize {
    let mut seen: Vec<&str> = Vec::new();
    for t in clause_tokens {
        if t.len() > 2 && !is_stopword(t) && !seen.contains(&t.as_str()) && words.iter().any(|w| w == t) {
            seen.push(t);
        }
    }
    seen.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn clauses_split_on_sentences_commas_and_action_connectives() {
        let c =
            clauses("Walk past the table and turn left. Stop at the door, then wait; go up the stairs and then stop.");
        assert_eq!(
            c,
            vec![
                "walk past the table",
                "turn left",
                "stop at the door",
                "wait",
                "go up the stairs",
                "stop"
            ]
        );
        // Every " and " is tried (version 1 tried only the first, and kept this one clause).
        let c = clauses("Walk past the table and chairs and turn left.");
        assert_eq!(c, vec!["walk past the table and chairs", "turn left"]);
        // A leading connective goes; the spans cut the original text.
        let text = "Then go up the stairs, and turn right and then stop.";
        let spans = clause_spans(text);
        let pieces: Vec<&str> = spans.iter().map(|&(a, b)| &text[a..b]).collect();
        assert_eq!(pieces, vec!["go up the stairs", "turn right", "stop"]);
        assert!(clauses(" , . ; ").is_empty());
    }

    #[test]
    fn stems_meet() {
        assert_eq!(
            tokens("Stairs couches Sofa doors glass"),
            vec!["stair", "couch", "couch", "door", "glass"]
        );
    }

    #[test]
    fn directions_and_rooms() {
        let t = tokens("go up the stairs and turn left into the bedroom");
        assert_eq!(directions(&t), vec![MoveDirection::GoUpstairs, MoveDirection::TurnLeft]);
        assert_eq!(rooms(&t), vec!["bedroom", "stair"]);
        assert!(room_cued(&["bedroom"], &tokens("bed lamp")));
        assert!(!room_cued(&["kitchen"], &tokens("bed lamp")));
        assert_eq!(
            overlap(&tokens("stop by the lamp near the bed"), &tokens("bed lamp lamp")),
            2
        );
    }
}

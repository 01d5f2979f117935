//! Making text safe to store and to show: keys masked, control characters escaped.
//!
//! Two kinds of text need care before they reach a file, a log or a terminal:
//!
//! - **Secrets.** A key can sit inside a URL (`https://user:sk-…@host/v1`,
//!   `…/v1?api-key=…`) or inside an error that quotes the file it came from (a TOML parse
//!   error shows the offending line, `api_key = "sk-…"`). [`mask_url`] masks one URL;
//!   [`mask_secrets`] masks every secret-looking value in free text (URLs in it, `sk-…`-style
//!   keys, values of key-ish fields, `Bearer` tokens). Masked values read `***`.
//! - **Control characters.** Episode ids, run names and model replies come from files and
//!   providers; printed raw, an ESC or CR in them can rewrite the terminal or forge a log line.
//!   [`escape_control`] writes them as `\x1b`, `\r`, `\u{202e}` …; [`for_terminal`] does both
//!   (masking, then escaping) and is what every printer of untrusted text uses.
//!
//! Masking is a best effort over known shapes, not a proof: the rule stays that keys are
//! given by environment variable (`api_key_env`), never in a file.

use std::borrow::Cow;

/// What a masked value reads.
pub const MASK: &str = "***";

/// Prefixes that mark a provider key whatever field holds it.
const KEY_PREFIXES: &[&str] = &[
    "sk-",
    "sk_",
    "rk-",
    "pk-",
    "hf_",
    "ghp_",
    "gho_",
    "ghs_",
    "github_pat_",
    "xoxb-",
    "xoxp-",
    "glpat-",
    "AIza",
    "AKIA",
];

/// Field (or query parameter) names whose value is a secret whatever it looks like.
fn strongly_secret(name: &str) -> bool {
    let n = name.to_ascii_lowercase().replace('-', "_");
    // `api_key_env` names a variable, it does not hold a key.
    if n.ends_with("_env") {
        return false;
    }
    const EXACT: &[&str] = &[
        "apikey",
        "api_key",
        "x_api_key",
        "secret",
        "password",
        "passwd",
        "pwd",
        "token",
        "authorization",
        "bearer",
        "access_key",
        "secret_key",
        "private_key",
        "client_secret",
        "access_token",
        "refresh_token",
        "auth_token",
        "id_token",
        "session_token",
        "sig",
        "signature",
        "subscription_key",
        "ocp_apim_subscription_key",
    ];
    EXACT.contains(&n.as_str())
        || n.ends_with("_api_key")
        || n.ends_with("apikey")
        || n.ends_with("_secret")
        || n.ends_with("_password")
        || n.ends_with("_token")
}

/// Names that hold a secret only when the value looks like one (`key = "flexvln"` is a
/// Redis key prefix; `key = "3f9a…"` is not).
fn weakly_secret(name: &str) -> bool {
    let n = name.to_ascii_lowercase().replace('-', "_");
    matches!(
        n.as_str(),
        "key" | "auth" | "code" | "credential" | "credentials" | "access"
    ) || n.ends_with("_key")
        || n.ends_with("_auth")
}

/// Whether a value has the shape of a key: a known prefix, or a long run of token
/// characters (base64/hex/url-safe) mixing letters and digits.
pub fn looks_like_key(v: &str) -> bool {
    let v = v.trim();
    if KEY_PREFIXES
        .iter()
        .any(|p| v.len() >= p.len() + 8 && v.starts_with(p) && v[p.len()..].chars().all(is_token_char))
    {
        return true;
    }
    // A long hex string, or a long mixed-case alphanumeric one (base64-ish): not model names
    // or dates (`gpt-4o-mini-2024-07-18` has no upper case).
    let hex = v.len() >= 32 && v.chars().all(|c| c.is_ascii_hexdigit());
    let mixed = v.len() >= 24
        && v.chars().all(is_token_char)
        && v.chars().any(|c| c.is_ascii_digit())
        && v.chars().any(|c| c.is_ascii_uppercase())
        && v.chars().any(|c| c.is_ascii_lowercase());
    hex || mixed
}

fn is_token_char(c: char) -> bool {
    c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '+' | '/' | '=' | '.' | '~')
}

/// A URL with its secrets masked: the password of the userinfo (and a user name that looks
/// like a key), and the values of key-ish query parameters (`api-key`, `key`, `token`, …) or
/// of parameters that look like keys. Text that does not parse as a URL is masked as free
/// text.
pub fn mask_url(url: &str) -> String {
    let Ok(mut u) = reqwest::Url::parse(url) else {
        return mask_url_text(url);
    };
    let mut changed = false;
    if u.password().is_some() {
        let _ = u.set_password(Some(MASK));
        changed = true;
    }
    if !u.username().is_empty() && looks_like_key(&percent_decode(u.username())) {
        let _ = u.set_username(MASK);
        changed = true;
    }
    if let Some(q) = u.query() {
        let masked = mask_query(q);
        if masked != q {
            u.set_query(Some(&masked));
            changed = true;
        }
    }
    if changed {
        u.to_string()
    } else {
        // Leave the text as written (no normalisation) when there is nothing to mask.
        url.to_string()
    }
}

/// `a=1&api-key=sk-x` -> `a=1&api-key=***`, keeping the other pairs as written.
fn mask_query(q: &str) -> String {
    q.split('&')
        .map(|pair| match pair.split_once('=') {
            Some((k, v)) => {
                let name = percent_decode(k);
                let value = percent_decode(v);
                if !v.is_empty() && (strongly_secret(&name) || weakly_secret(&name) || looks_like_key(&value)) {
                    format!("{k}={MASK}")
                } else {
                    pair.to_string()
                }
            }
            None => pair.to_string(),
        })
        .collect::<Vec<_>>()
        .join("&")
}

fn percent_decode(s: &str) -> String {
    let b = s.as_bytes();
    let mut out = Vec::with_capacity(b.len());
    let mut i = 0;
    while i < b.len() {
        if b[i] == b'%' && i + 2 < b.len() {
            if let (Some(h), Some(l)) = (hex_val(b[i + 1]), hex_val(b[i + 2])) {
                out.push(h * 16 + l);
                i += 3;
                continue;
            }
        }
        out.push(if b[i] == b'+' { b' ' } else { b[i] });
        i += 1;
    }
    String::from_utf8_lossy(&out).into_owned()
}

fn hex_val(c: u8) -> Option<u8> {
    (c as char).to_digit(16).map(|d| d as u8)
}

/// A URL-like piece of text that did not parse: mask userinfo and query values by shape.
fn mask_url_text(s: &str) -> String {
    let mut out = s.to_string();
    if let Some(scheme_end) = out.find("://") {
        let rest_start = scheme_end + 3;
        let authority_end = out[rest_start..]
            .find(['/', '?', '#'])
            .map_or(out.len(), |i| rest_start + i);
        if let Some(at) = out[rest_start..authority_end].rfind('@') {
            out.replace_range(rest_start..rest_start + at, MASK);
        }
    }
    if let Some(qs) = out.find('?') {
        let end = out[qs..].find('#').map_or(out.len(), |i| qs + i);
        let masked = mask_query(&out[qs + 1..end]);
        out.replace_range(qs + 1..end, &masked);
    }
    out
}

/// Free text with every secret-looking value masked: URLs in it (see [`mask_url`]), values of
/// key-ish fields (`api_key = "…"`, `"token": "…"`, `password: …`), `Bearer …`, and
/// anything with a provider key's shape (`sk-…`, `hf_…`, …). Text without any of them comes
/// back borrowed.
pub fn mask_secrets(text: &str) -> Cow<'_, str> {
    if !might_hold_secret(text) {
        return Cow::Borrowed(text);
    }
    let mut out = mask_urls_in(text);
    out = mask_bearer(&out);
    out = mask_assignments(&out);
    out = mask_key_shapes(&out);
    if out == text {
        Cow::Borrowed(text)
    } else {
        Cow::Owned(out)
    }
}

/// A cheap pre-check, so that log lines and errors without anything secret-like cost a scan.
fn might_hold_secret(text: &str) -> bool {
    let lower_has = |needle: &str| {
        text.as_bytes()
            .windows(needle.len())
            .any(|w| w.eq_ignore_ascii_case(needle.as_bytes()))
    };
    text.contains("://")
        || KEY_PREFIXES.iter().any(|p| text.contains(p))
        || lower_has("key")
        || lower_has("token")
        || lower_has("secret")
        || lower_has("pass")
        || lower_has("pwd")
        || lower_has("auth")
        || lower_has("bearer")
        || lower_has("sig")
        || lower_has("code")
        || lower_has("credential")
        || lower_has("access")
}

/// Where a URL that starts at `start` ends in free text.
fn url_end(text: &str, start: usize) -> usize {
    text[start..]
        .find(|c: char| c.is_whitespace() || matches!(c, '"' | '\'' | '`' | '<' | '>' | ')' | ']' | '}' | '|' | ','))
        .map_or(text.len(), |i| start + i)
}

fn mask_urls_in(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while let Some(rel) = text[i..].find("://") {
        let sep = i + rel;
        // The scheme: letters, digits, `+`, `-`, `.` before `://`.
        let start = text[..sep]
            .char_indices()
            .rev()
            .take_while(|(_, c)| c.is_ascii_alphanumeric() || matches!(c, '+' | '-' | '.'))
            .last()
            .map_or(sep, |(j, _)| j);
        let end = url_end(text, sep + 3);
        out.push_str(&text[i..start]);
        out.push_str(&mask_url(&text[start..end]));
        i = end;
    }
    out.push_str(&text[i..]);
    out
}

/// `name = value`, `name: value`, `"name": "value"` with a key-ish name: mask the value.
fn mask_assignments(text: &str) -> String {
    let bytes = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut last = 0;
    let mut i = 0;
    while i < bytes.len() {
        let c = bytes[i];
        if c != b'=' && c != b':' {
            i += 1;
            continue;
        }
        // `://` belongs to a URL, `::` to a path, `==`/`=>`/`>=` are not assignments.
        if bytes.get(i + 1).is_some_and(|n| matches!(n, b'/' | b':' | b'=' | b'>')) || (i > 0 && bytes[i - 1] == b':') {
            i += 1;
            continue;
        }
        // The name before the separator, past spaces and a closing quote.
        let mut j = i;
        while j > 0 && matches!(bytes[j - 1], b' ' | b'\t') {
            j -= 1;
        }
        if j > 0 && matches!(bytes[j - 1], b'"' | b'\'') {
            j -= 1;
        }
        let name_end = j;
        while j > 0 && (bytes[j - 1].is_ascii_alphanumeric() || matches!(bytes[j - 1], b'_' | b'-' | b'.')) {
            j -= 1;
        }
        let name = text[j..name_end].trim_matches(|c| c == '"' || c == '\'');
        let name = name.rsplit('.').next().unwrap_or(name);
        if name.is_empty() {
            i += 1;
            continue;
        }
        // The value after the separator: a quoted string, or a bare run of token characters.
        let mut k = i + 1;
        while k < bytes.len() && matches!(bytes[k], b' ' | b'\t') {
            k += 1;
        }
        let (v_start, v_end) = match bytes.get(k) {
            Some(q @ (b'"' | b'\'')) => {
                // To the closing quote, or the end of the line for an unterminated one.
                let close = text[k + 1..].find([*q as char, '\n']).map_or(text.len(), |e| k + 1 + e);
                (k + 1, close)
            }
            _ => {
                // `*` too: a value masked already (`Bearer ***`) is one word.
                let word_end = |from: usize| {
                    text[from..]
                        .find(|c: char| !is_token_char(c) && !matches!(c, ':' | '@' | '*'))
                        .map_or(text.len(), |e| from + e)
                };
                let mut e = word_end(k);
                // `Authorization: Bearer <token>`: the scheme and its token are one value.
                let word = &text[k..e];
                if (word.eq_ignore_ascii_case("bearer") || word.eq_ignore_ascii_case("basic"))
                    && bytes.get(e) == Some(&b' ')
                {
                    e = word_end(e + 1);
                }
                (k, e)
            }
        };
        let value = &text[v_start..v_end];
        let secret = !value.is_empty()
            && value != MASK
            && (strongly_secret(name) || (weakly_secret(name) && looks_like_key(value)));
        if secret {
            out.push_str(&text[last..v_start]);
            out.push_str(MASK);
            last = v_end;
            i = v_end.max(i + 1);
        } else {
            i += 1;
        }
    }
    out.push_str(&text[last..]);
    out
}

/// `Bearer <token>` -> `Bearer ***`.
fn mask_bearer(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut last = 0;
    let lower = text.to_ascii_lowercase();
    let mut from = 0;
    while let Some(rel) = lower[from..].find("bearer ") {
        let start = from + rel + "bearer ".len();
        let end = text[start..]
            .find(|c: char| !is_token_char(c))
            .map_or(text.len(), |e| start + e);
        if end > start && &text[start..end] != MASK {
            out.push_str(&text[last..start]);
            out.push_str(MASK);
            last = end;
        }
        from = end.max(start);
    }
    out.push_str(&text[last..]);
    out
}

/// Words with a provider key's prefix (`sk-…`, `hf_…`): keep the prefix, mask the rest.
fn mask_key_shapes(text: &str) -> String {
    let mut out = String::with_capacity(text.len());
    let mut last = 0;
    let mut i = 0;
    while i < text.len() {
        let at_word_start = i == 0 || !text[..i].chars().next_back().is_some_and(is_token_char);
        if at_word_start {
            if let Some(p) = KEY_PREFIXES.iter().find(|p| text[i..].starts_with(*p)) {
                let body_start = i + p.len();
                let end = text[body_start..]
                    .find(|c: char| !is_token_char(c))
                    .map_or(text.len(), |e| body_start + e);
                if end - body_start >= 8 {
                    out.push_str(&text[last..body_start]);
                    out.push_str(MASK);
                    last = end;
                    i = end;
                    continue;
                }
            }
        }
        i += text[i..].chars().next().map_or(1, char::len_utf8);
    }
    out.push_str(&text[last..]);
    out
}

/// Whether a character must not reach a terminal raw: C0 controls, DEL, C1 controls, and the
/// bidirectional overrides and isolates that reorder what is shown.
fn is_unsafe(c: char) -> bool {
    c.is_control() || matches!(c, '\u{202a}'..='\u{202e}' | '\u{2066}'..='\u{2069}' | '\u{200e}' | '\u{200f}')
}

fn push_escaped(out: &mut String, c: char) {
    match c {
        '\n' => out.push_str("\\n"),
        '\r' => out.push_str("\\r"),
        '\t' => out.push_str("\\t"),
        c if (c as u32) < 0x80 => out.push_str(&format!("\\x{:02x}", c as u32)),
        c => out.push_str(&format!("\\u{{{:x}}}", c as u32)),
    }
}

/// A one-line value (an id, a name, a reply snippet) with every control character written
/// as an escape (`\x1b`, `\n`, `\r`, `\u{9b}`, `\u{202e}`); a backslash is left as it is.
pub fn escape_control(s: &str) -> Cow<'_, str> {
    if !s.chars().any(is_unsafe) {
        return Cow::Borrowed(s);
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        if is_unsafe(c) {
            push_escaped(&mut out, c);
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
}

/// A message of several lines (an error with its causes, a TOML error with its snippet):
/// like [`escape_control`] but line breaks (`\n`) are kept.
pub fn escape_control_multiline(s: &str) -> Cow<'_, str> {
    if !s.chars().any(|c| c != '\n' && is_unsafe(c)) {
        return Cow::Borrowed(s);
    }
    let mut out = String::with_capacity(s.len() + 8);
    for c in s.chars() {
        if c != '\n' && is_unsafe(c) {
            push_escaped(&mut out, c);
        } else {
            out.push(c);
        }
    }
    Cow::Owned(out)
}

/// Untrusted text about to be printed (a message of one or more lines): secrets masked,
/// control characters escaped, line breaks kept.
pub fn for_terminal(s: &str) -> String {
    escape_control_multiline(&mask_secrets(s)).into_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn urls_lose_userinfo_passwords_and_key_parameters() {
        assert_eq!(
            mask_url("https://user:sk-abcdef0123456789@api.example.com/v1"),
            "https://user:***@api.example.com/v1"
        );
        assert_eq!(
            mask_url("https://example.com/v1?api-key=abc123&model=x"),
            "https://example.com/v1?api-key=***&model=x"
        );
        assert_eq!(
            mask_url("https://example.com/v1?key=AIzaSyA0123456789abcdefgh"),
            "https://example.com/v1?key=***"
        );
        // A lone user name that is a key.
        assert_eq!(
            mask_url("https://sk-proj-0123456789abcdef@host/v1"),
            "https://***@host/v1"
        );
        // Nothing secret: as written.
        assert_eq!(mask_url("http://127.0.0.1:8080/v1"), "http://127.0.0.1:8080/v1");
        assert_eq!(
            mask_url("https://h/v1?model=gpt-4o&n=2"),
            "https://h/v1?model=gpt-4o&n=2"
        );
    }

    #[test]
    fn free_text_is_masked_by_shape_and_by_field_name() {
        let toml_err = "TOML parse error at line 3, column 1\n  |\n3 | api_key = \"sk-live-0123456789abcdef\"\n  | ^^^^^^^\nunknown field `api_key`";
        let m = mask_secrets(toml_err);
        assert!(!m.contains("0123456789abcdef"), "{m}");
        assert!(
            m.contains("api_key = \"***\"") && m.contains("unknown field `api_key`"),
            "{m}"
        );
        // An unterminated value is masked to the end of its line, not beyond.
        let m = mask_secrets("3 | api_key = \"sk-live-0123456789abcdef\n  |  ^\ninvalid basic string\n");
        assert_eq!(m, "3 | api_key = \"***\n  |  ^\ninvalid basic string\n");
        // Key-ish names mask any value; `api_key_env` names a variable and stays.
        assert_eq!(mask_secrets("password: hunter2"), "password: ***");
        assert_eq!(
            mask_secrets("api_key_env = \"OPENAI_API_KEY\""),
            "api_key_env = \"OPENAI_API_KEY\""
        );
        assert_eq!(mask_secrets("\"token\": \"abc\""), "\"token\": \"***\"");
        // Weak names only when the value looks like a key.
        assert_eq!(mask_secrets("key = \"flexvln\""), "key = \"flexvln\"");
        assert_eq!(
            mask_secrets("key = \"9f86d081884c7d659a2feaa0c55ad015\""),
            "key = \"***\""
        );
        // Counts and limits are not secrets.
        assert_eq!(
            mask_secrets("max_tokens = 512, tpm = 200000"),
            "max_tokens = 512, tpm = 200000"
        );
        // Bare keys, bearer tokens and URLs inside messages.
        assert_eq!(
            mask_secrets("invalid type: string \"sk-abcdefghijklmnop\", expected u32"),
            "invalid type: string \"sk-***\", expected u32"
        );
        assert_eq!(mask_secrets("Authorization: Bearer abc.def-ghi"), "Authorization: ***");
        assert_eq!(mask_secrets("sent Bearer abcdefgh"), "sent Bearer ***");
        assert_eq!(
            mask_secrets("error sending request for url (http://127.0.0.1:9/v1/chat/completions?api-key=s3cr3t)"),
            "error sending request for url (http://127.0.0.1:9/v1/chat/completions?api-key=***)"
        );
        assert_eq!(
            mask_secrets("base_url: an http(s) URL, found `ftp://u:pw@h/`"),
            "base_url: an http(s) URL, found `ftp://u:***@h/`"
        );
        // Ordinary text is untouched (and borrowed).
        let plain = "model `m`: call failed after 6 attempt(s): HTTP 503 server error";
        assert!(matches!(mask_secrets(plain), Cow::Borrowed(_)));
        assert_eq!(
            mask_secrets("a sha256 of 9f86d081884c7d659a2feaa0c55ad015"),
            "a sha256 of 9f86d081884c7d659a2feaa0c55ad015"
        );
    }

    #[test]
    fn control_characters_are_escaped_for_the_terminal() {
        assert_eq!(escape_control("ep\x1b[2J1\r\x07"), "ep\\x1b[2J1\\r\\x07");
        assert_eq!(escape_control("a\nb\tc\u{9b}d\u{202e}e"), "a\\nb\\tc\\u{9b}d\\u{202e}e");
        assert_eq!(escape_control("plain 中文 ok"), "plain 中文 ok");
        assert!(matches!(escape_control("plain"), Cow::Borrowed(_)));
        assert_eq!(
            escape_control_multiline("line 1\nid \x1b]0;x\x07"),
            "line 1\nid \\x1b]0;x\\x07"
        );
        assert_eq!(for_terminal("x sk-0123456789abcdef \x1b"), "x sk-*** \\x1b");
    }
}

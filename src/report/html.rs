//! The report as one self-contained HTML page: inline CSS, inline SVG, and two small
//! inline scripts, no external resource (no font, image, stylesheet, script or CDN).
//!
//! The first script, at the top of `<head>`, records every error the page raises (script
//! errors, failed resource loads, unhandled rejections, `console.error`) in
//! `window.__reportErrors`. The last, at the end of `<body>`, wires the "open all plots"
//! button and, when the page is opened as `report.html#selftest`, checks it: it opens every
//! `<details>`, requires each plot's SVG to have drawn something (a non-empty bounding box
//! inside its viewBox, graph nodes and the agent's path) and the number of plots to match
//! `<body data-plots>`, and writes the verdict as JSON into `<body data-selftest>`, where
//! a headless browser's `--dump-dom` can read it (the browser test does).

use std::collections::HashMap;
use std::fmt::Write;

use super::plot::{self, AGENT_COLOUR, GOAL_COLOUR, GT_COLOUR, GUIDANCE_COLOUR, INFEASIBLE_COLOUR};
use super::tables::{escape_html, fixed, Table};
use super::AnalysedRun;
use crate::agents::EpisodeRecord;
use crate::benchmark::metrics::{is_percentage, EpisodeMetrics};
use crate::benchmark::score::ScoringContext;
use crate::benchmark::{DatasetKind, Episode, Goal};

const CSS: &str = r#"
body { font: 14px/1.45 system-ui, -apple-system, "Segoe UI", sans-serif; color: #1b1b1b; margin: 24px auto; max-width: 1400px; padding: 0 16px; }
h1 { font-size: 22px; } h2 { font-size: 18px; margin-top: 32px; border-bottom: 1px solid #ddd; } h3 { font-size: 15px; }
table.t { border-collapse: collapse; margin: 12px 0 4px; font-variant-numeric: tabular-nums; }
table.t caption { text-align: left; font-weight: 600; padding: 4px 0; }
table.t th, table.t td { border-top: 1px solid #ccc; border-bottom: 1px solid #ccc; padding: 3px 9px; text-align: left; vertical-align: top; }
table.t thead th { border-bottom: 2px solid #555; background: #f6f6f6; }
table.t th.group { text-align: center; border-bottom: 1px solid #999; }
table.t .num { text-align: right; white-space: nowrap; }
ul.notes { margin: 2px 0 14px; padding-left: 18px; color: #555; font-size: 12.5px; }
.legend span.sw { display: inline-block; width: 22px; height: 6px; margin: 0 4px 2px 12px; vertical-align: middle; }
.legend span.ring { display: inline-block; width: 10px; height: 10px; border-radius: 50%; margin: 0 4px 0 12px; vertical-align: middle; }
details.ep { border: 1px solid #ddd; border-radius: 4px; margin: 6px 0; padding: 4px 8px; }
details.ep summary { cursor: pointer; }
details.ep summary code { font-weight: 600; }
.ep-body { display: flex; gap: 18px; flex-wrap: wrap; margin-top: 8px; }
.ep-body svg { background: #fcfcfc; border: 1px solid #eee; max-width: 100%; height: auto; }
.ep-text { flex: 1 1 380px; min-width: 320px; }
.ep-text .instr { font-style: italic; }
ol.guidances li.infeasible { color: #777; }
ol.guidances .dir { font-variant: small-caps; color: #555; }
ol.guidances .meta { color: #666; font-size: 12.5px; }
.fail { color: #b3261e; } .ok { color: #1e7b34; }
button { font: inherit; padding: 2px 10px; }
"#;

/// Records every error of the page (first thing in `<head>`).
const ERROR_CAPTURE: &str = r#"
window.__reportErrors = [];
window.addEventListener('error', function (e) {
  var t = e.target;
  window.__reportErrors.push(t && t !== window && (t.src || t.href) ? 'failed to load ' + (t.src || t.href) : 'error: ' + e.message);
}, true);
window.addEventListener('unhandledrejection', function (e) { window.__reportErrors.push('unhandled rejection: ' + e.reason); });
(function () {
  var original = console.error;
  console.error = function () { window.__reportErrors.push('console.error: ' + Array.prototype.join.call(arguments, ' ')); return original.apply(console, arguments); };
})();
"#;

/// The "open all" button and the self-test (end of `<body>`).
const PAGE_SCRIPT: &str = r#"
(function () {
  var all = document.querySelectorAll('details.ep');
  var button = document.getElementById('toggle-plots');
  if (button) button.addEventListener('click', function () {
    var open = button.getAttribute('data-open') !== 'yes';
    for (var i = 0; i < all.length; i++) all[i].open = open;
    button.setAttribute('data-open', open ? 'yes' : 'no');
    button.textContent = open ? 'close all plots' : 'open all plots';
  });
  if (location.hash !== '#selftest') return;
  var details = document.querySelectorAll('details');
  for (var i = 0; i < details.length; i++) details[i].open = true;
  var problems = [];
  var svgs = document.querySelectorAll('svg.plot');
  for (var j = 0; j < svgs.length; j++) {
    var s = svgs[j], b = s.getBBox(), vb = s.viewBox.baseVal;
    if (!(b.width > 0 && b.height > 0)) problems.push(s.id + ': nothing drawn (empty bounding box)');
    if (b.x < -1 || b.y < -1 || b.x + b.width > vb.width + 1 || b.y + b.height > vb.height + 1) problems.push(s.id + ': drawing outside its viewBox');
    if (!s.querySelector('.node')) problems.push(s.id + ': no graph nodes');
    var agent = s.querySelector('.agent');
    if (!agent || agent.points.numberOfItems < 1) problems.push(s.id + ': no agent path');
    var r = s.getBoundingClientRect();
    if (!(r.width > 0 && r.height > 0)) problems.push(s.id + ': not laid out');
  }
  var expected = Number(document.body.getAttribute('data-plots'));
  if (svgs.length !== expected) problems.push(svgs.length + ' plots on the page, ' + expected + ' expected');
  var result = { svgs: svgs.length, problems: problems, errors: window.__reportErrors.slice() };
  result.ok = problems.length === 0 && result.errors.length === 0;
  document.body.setAttribute('data-selftest', JSON.stringify(result));
})();
"#;

fn section(s: &mut String, id: &str, title: &str, tables: &[&Table]) {
    // Only the comparisons can be empty (a report of runs that share no split).
    if tables.is_empty() {
        return;
    }
    let _ = write!(s, "<section id=\"{id}\">\n<h2>{}</h2>\n", escape_html(title));
    for t in tables {
        s.push_str(&t.html());
    }
    s.push_str("</section>\n");
}

/// The whole page.
pub fn page(
    runs: &[AnalysedRun],
    contexts: &HashMap<(DatasetKind, String), ScoringContext>,
    tables: &[Table],
) -> String {
    let plots: usize = runs.iter().map(|r| r.plots.len()).sum();
    let mut s = String::with_capacity(64 * 1024 + plots * 24 * 1024);
    let _ = write!(
        s,
        "<!DOCTYPE html>\n<html lang=\"en\">\n<head>\n<meta charset=\"utf-8\">\n<meta name=\"viewport\" content=\"width=device-width, initial-scale=1\">\n<title>flexvln report: {}</title>\n<script>{ERROR_CAPTURE}</script>\n<style>{CSS}</style>\n</head>\n<body data-plots=\"{plots}\">\n",
        escape_html(&runs.iter().map(|r| r.summary.name.as_str()).collect::<Vec<_>>().join(", "))
    );
    let _ = write!(
        s,
        "<h1>flexvln report</h1>\n<p>{} run(s), written by flexvln {} from the run directories' files. Sections: <a href=\"#metrics\">metrics</a>, <a href=\"#cost\">cost and latency</a>, <a href=\"#outcomes\">outcomes</a>, <a href=\"#plots\">trajectory plots</a>.</p>\n",
        runs.len(),
        env!("CARGO_PKG_VERSION")
    );
    for (id, title, pick) in super::sections() {
        section(
            &mut s,
            id,
            title,
            &tables.iter().filter(|t| pick(t)).collect::<Vec<_>>(),
        );
    }
    s.push_str("<section id=\"plots\">\n<h2>Trajectory plots</h2>\n");
    let _ = write!(
        s,
        "<p class=\"legend\">Top-down view of the scan's navigation graph (storeys the episode does not touch are left out):<span class=\"sw\" style=\"background:{GT_COLOUR}\"></span>ground truth<span class=\"sw\" style=\"background:{AGENT_COLOUR}\"></span>agent<span class=\"ring\" style=\"border:2px solid {GOAL_COLOUR}\"></span>goal viewpoint<span class=\"ring\" style=\"background:#fff;border:2px solid #111;border-radius:0\"></span>start<span class=\"ring\" style=\"background:{GUIDANCE_COLOUR}\"></span>guidance <i>n</i>, where it was issued<span class=\"ring\" style=\"background:{INFEASIBLE_COLOUR}\"></span>found infeasible. Hover for details.</p>\n<p><button id=\"toggle-plots\" type=\"button\">open all plots</button></p>\n"
    );
    for (k, run) in runs.iter().enumerate() {
        let m = &run.files.manifest;
        let Some(ctx) = contexts.get(&(m.dataset, m.split.clone())) else {
            continue;
        };
        let by_id: HashMap<&str, &Episode> = ctx.episodes.iter().map(|e| (e.instr_id.as_str(), e)).collect();
        let _ = write!(
            s,
            "<h3 id=\"plots-{k}\">{}: {} of {} episodes</h3>",
            escape_html(&run.summary.name),
            run.plots.len(),
            run.files.records.len()
        );
        s.push('\n');
        for &i in &run.plots {
            let rec = &run.files.records[i];
            let (Some(ep), Some(graph)) = (by_id.get(rec.instr_id.as_str()), ctx.graphs.get(&rec.scan)) else {
                continue;
            };
            let id = format!("plot-{k}-{}", sanitize(&rec.instr_id));
            episode_block(
                &mut s,
                &id,
                graph,
                ep,
                rec,
                &run.outcomes[i],
                run.rows.get(&rec.instr_id),
            );
        }
    }
    s.push_str("</section>\n");
    let _ = write!(s, "<script>{PAGE_SCRIPT}</script>\n</body>\n</html>\n");
    s
}

/// An id-safe form of an episode id.
fn sanitize(id: &str) -> String {
    id.chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || c == '-' || c == '_' {
                c
            } else {
                '_'
            }
        })
        .collect()
}

fn metrics_text(m: Option<&EpisodeMetrics>) -> String {
    let Some(m) = m else { return "not scored".into() };
    m.values()
        .map(|(k, v)| {
            let name = k.to_uppercase().replace("NDTW", "nDTW").replace("SDTW", "sDTW");
            if is_percentage(k) {
                format!("{name} {}", fixed(v * 100.0, 0))
            } else {
                format!("{name} {} m", fixed(v, 2))
            }
        })
        .collect::<Vec<_>>()
        .join(" · ")
}

fn episode_block(
    s: &mut String,
    id: &str,
    graph: &crate::env::NavGraph,
    ep: &Episode,
    rec: &EpisodeRecord,
    outcome: &str,
    metrics: Option<&EpisodeMetrics>,
) {
    let class = if outcome == "success" { "ok" } else { "fail" };
    let _ = write!(
        s,
        "<details class=\"ep\" id=\"{id}-d\"><summary><code>{}</code> <span class=\"{class}\">{}</span> · {} · {} LLM calls, ${:.4}</summary>\n<div class=\"ep-body\">{}<div class=\"ep-text\">",
        escape_html(&rec.instr_id),
        escape_html(outcome),
        escape_html(&metrics_text(metrics)),
        rec.llm_calls,
        rec.cost_usd,
        plot::trajectory_svg(graph, ep, rec, id)
    );
    let _ = write!(s, "<p class=\"instr\">{}</p>", escape_html(&rec.instruction));
    let _ =
        write!(
        s,
        "<p>Scan <code>{}</code>; {} viewpoints visited; {} planner calls, {} arbitrations; ended: <b>{}</b>{}.</p>",
        escape_html(&rec.scan),
        rec.trajectory.len(),
        rec.planner_calls,
        rec.arbitrations,
        escape_html(rec.end_reason.as_str()),
        rec.error.as_deref().map(|e| format!(" ({})", escape_html(e))).unwrap_or_default()
    );
    if !rec.steps.is_empty() {
        // An agent that picks each viewpoint itself (NavGPT): its ReAct steps.
        s.push_str("<ol class=\"guidances\">");
        for st in &rec.steps {
            let _ = write!(
                s,
                "<li class=\"feasible\"><span class=\"dir\">{}</span> {}{}</li>",
                escape_html(&st.action),
                escape_html(&st.thought),
                st.summary
                    .as_deref()
                    .map(|h| format!(" <span class=\"meta\">— history: {}</span>", escape_html(h)))
                    .unwrap_or_default()
            );
        }
        s.push_str("</ol>");
    } else if rec.plans.is_empty() {
        s.push_str("<p>No guidance was issued.</p>");
    } else {
        s.push_str("<ol class=\"guidances\">");
        for p in &rec.plans {
            let feasible = p.feasible != Some(false);
            let verdict = match (p.feasible, p.verdict_reason.as_deref().map(|r| r.trim_end_matches('.'))) {
                (Some(true), Some(r)) => format!("feasible: {r}"),
                (Some(false), Some(r)) => format!("infeasible: {r}"),
                (Some(f), None) => {
                    if f {
                        "feasible".into()
                    } else {
                        "infeasible".into()
                    }
                }
                (None, _) => "not verified".into(),
            };
            let mut by: Vec<(&str, usize)> = Vec::new();
            for m in &p.moves {
                match by.iter_mut().find(|(k, _)| *k == m.decided_by) {
                    Some((_, n)) => *n += 1,
                    None => by.push((&m.decided_by, 1)),
                }
            }
            let moves = match p.moves.len() {
                0 => "no move".to_string(),
                n => format!(
                    "{n} move{} ({})",
                    if n == 1 { "" } else { "s" },
                    by.iter()
                        .map(|(k, n)| format!("{k} {n}"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            };
            let title: String = p.moves.iter().map(|m| m.text.as_str()).collect::<Vec<_>>().join("; ");
            let _ = write!(
                s,
                "<li class=\"{}\"><span class=\"dir\">{}</span> {} <span class=\"meta\" title=\"{}\">— {}; {}{}</span></li>",
                if feasible { "feasible" } else { "infeasible" },
                escape_html(&p.direction),
                escape_html(&p.guidance),
                escape_html(&title),
                escape_html(&verdict),
                moves,
                if p.stopped { "; the followers stopped" } else { "" }
            );
        }
        s.push_str("</ol>");
    }
    if let Goal::Object { obj_id, .. } = &ep.goal {
        let _ = write!(
            s,
            "<p>Target phrase: {}; predicted object {} (ground truth {}).</p>",
            rec.target_phrase
                .as_deref()
                .map(escape_html)
                .unwrap_or_else(|| "–".into()),
            rec.pred_obj_id
                .as_deref()
                .map(escape_html)
                .unwrap_or_else(|| "–".into()),
            escape_html(obj_id)
        );
    }
    s.push_str("</div></div></details>\n");
}

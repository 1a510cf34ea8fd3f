//! `report.md`: the run's one file to attach to a test record: the verdict and its exit code,
//! the criteria, the one-screen report, the figures, the configuration and the provenance.

use std::fmt::Write as _;
use std::path::Path;

use provenance::Provenance;

use crate::criteria::Verdict;

/// What the report is made of (all already computed by the run).
pub(crate) struct ReportMd<'a> {
    pub dir: &'a Path,
    pub exit_code: u8,
    pub screen: &'a str,
    pub verdicts: &'a [Verdict],
    pub config_toml: &'a str,
    pub provenance: &'a Provenance,
    /// The figures were drawn (not `--no-plots`).
    pub figures: bool,
}

/// The verdict line of an exit code (the codes of `rehearse --help`).
pub(crate) fn outcome(code: u8, verdicts: &[Verdict]) -> String {
    let failed = verdicts.iter().filter(|v| !v.pass).count();
    match code {
        0 if verdicts.is_empty() => "PASS: every process succeeded (no --criteria given)".into(),
        0 => format!("PASS: every process succeeded and all {} criteria held", verdicts.len()),
        5 if failed > 0 => format!("FAIL: {failed} of {} criteria failed; every process succeeded", verdicts.len()),
        5 => "FAIL: the controller ended the run outside its design (--on-outside-design exit)".into(),
        2 => "FAILED: a process refused its input (exit 2)".into(),
        c if c > 128 => format!("INTERRUPTED: signal {} reached rehearse", c - 128),
        _ => "FAILED: a process failed or an output is missing (see stderr)".into(),
    }
}

/// The criteria as a Markdown table.
pub(crate) fn criteria_table(verdicts: &[Verdict]) -> String {
    if verdicts.is_empty() {
        return "No criteria given (`--criteria`).\n".into();
    }
    let mut t = String::from("| criterion | value | verdict |\n| --- | --- | --- |\n");
    for v in verdicts {
        let value = v.value.map_or("not in this run's figures".to_string(), |x| format!("{x}"));
        let _ = writeln!(t, "| `{}` | {value} | {} |", v.criterion, if v.pass { "pass" } else { "FAIL" });
    }
    t
}

/// Writes `dir/report.md` atomically.
pub(crate) fn write(r: &ReportMd<'_>) -> std::io::Result<()> {
    let mut md = String::from("# Rehearsal report\n\n");
    let _ = writeln!(md, "**{}** (exit {}).\n", outcome(r.exit_code, r.verdicts), r.exit_code);
    md.push_str("## Criteria\n\n");
    md.push_str(&criteria_table(r.verdicts));
    md.push_str("\n## One-screen report\n\n```text\n");
    md.push_str(r.screen.trim_end_matches('\n'));
    md.push_str("\n```\n\n## Figures\n\n");
    let figures = figures_in(r.dir);
    if figures.is_empty() {
        md.push_str("None drawn (`--no-plots`, or the run ended before its figures).\n");
    }
    for f in &figures {
        let _ = writeln!(md, "![{f}]({f})\n");
    }
    md.push_str("## Configuration (config.toml, as both processes read it)\n\n```toml\n");
    md.push_str(r.config_toml.trim_end_matches('\n'));
    md.push_str("\n```\n\n## Provenance\n\n");
    md.push_str(&r.provenance.markdown_table());
    md.push_str(&format!(
        "\n## Files\n\n`summary.json` (every figure, `criteria`, `provenance`), `timing.json` (latency percentiles), \
         `trajectory.csv`, `*.hist.txt` (latency histograms){}, `config.toml`; `plant/` and `controller/` hold each \
         process's own outputs.\n",
        if r.figures { ", `*.png`" } else { "" }
    ));
    runtime::files::write_atomic(&r.dir.join("report.md"), &md)
}

/// The PNG figures in `dir`, the path first, then by name.
fn figures_in(dir: &Path) -> Vec<String> {
    let mut names: Vec<String> = std::fs::read_dir(dir)
        .map(|d| d.flatten().filter_map(|e| e.file_name().into_string().ok()).filter(|n| n.ends_with(".png")).collect())
        .unwrap_or_default();
    names.sort_by_key(|n| (n != "xy.png", n.clone()));
    names
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::criteria::{judge, parse};
    use serde_json::json;

    #[test]
    fn the_report_holds_the_verdict_criteria_screen_figures_configuration_and_provenance() {
        let t = testkit::TempDir::new("report-md");
        let dir = t.join("run");
        std::fs::create_dir_all(&dir).unwrap();
        for f in ["solve_us_hist.png", "xy.png", "a.txt"] {
            std::fs::write(dir.join(f), "x").unwrap();
        }
        let verdicts = judge(&parse("late_torques<=0,round_trip_us.p99<=500").unwrap(), &json!({"late_torques": 3}), &json!({}));
        let p = Provenance::collect("rehearse test", &["rehearse".into()], std::time::SystemTime::now());
        let r = ReportMd { dir: &dir, exit_code: 5, screen: "  tracking     gamma0 371.886\n", verdicts: &verdicts, config_toml: "[simulation]\nperiod_s = 0.1\n", provenance: &p, figures: true };
        write(&r).unwrap();
        let md = std::fs::read_to_string(dir.join("report.md")).unwrap();
        assert!(md.contains("**FAIL: 2 of 2 criteria failed; every process succeeded** (exit 5)."), "{md}");
        assert!(md.contains("| `late_torques<=0` | 3 | FAIL |") && md.contains("| `round_trip_us.p99<=500` | not in this run's figures | FAIL |"), "{md}");
        assert!(md.contains("gamma0 371.886") && md.contains("period_s = 0.1") && md.contains(&format!("| pid | {} |", p.pid)));
        let xy = md.find("![xy.png](xy.png)").unwrap();
        assert!(xy < md.find("![solve_us_hist.png](solve_us_hist.png)").unwrap() && !md.contains("a.txt)"));
    }

    #[test]
    fn outcomes_follow_the_exit_codes() {
        let pass = judge(&parse("a<=1").unwrap(), &json!({"a": 0}), &json!({}));
        assert!(outcome(0, &[]).starts_with("PASS") && outcome(0, &pass).contains("all 1 criteria held"));
        assert!(outcome(1, &pass).starts_with("FAILED") && outcome(2, &[]).contains("exit 2"));
        assert!(outcome(5, &pass).contains("--on-outside-design exit"));
        assert_eq!(outcome(130, &[]), "INTERRUPTED: signal 2 reached rehearse");
    }
}

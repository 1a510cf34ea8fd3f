//! `--criteria`: pass/fail bounds on the run's figures, e.g.
//! `late_torques<=0,round_trip_us.p99<=500`.
//!
//! Each criterion is `figure OP bound` with OP one of `<=`, `<`, `>=`, `>`, `==`; `figure` is a
//! dotted path into summary.json (`faults.watchdog_trips`), else into timing.json
//! (`round_trip_us.p99`). A criterion whose figure the run did not produce (or is not a
//! number) fails: a typo must not pass a test.

use serde_json::Value;

/// Longest `--criteria` text accepted, and most criteria.
const MAX_TEXT: usize = 4096;
const MAX_CRITERIA: usize = 64;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Op {
    Le,
    Lt,
    Ge,
    Gt,
    Eq,
}

impl Op {
    fn text(self) -> &'static str {
        match self {
            Op::Le => "<=",
            Op::Lt => "<",
            Op::Ge => ">=",
            Op::Gt => ">",
            Op::Eq => "==",
        }
    }

    fn holds(self, value: f64, bound: f64) -> bool {
        match self {
            Op::Le => value <= bound,
            Op::Lt => value < bound,
            Op::Ge => value >= bound,
            Op::Gt => value > bound,
            Op::Eq => value == bound,
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Criterion {
    pub figure: String,
    pub op: Op,
    pub bound: f64,
}

impl std::fmt::Display for Criterion {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}{}{}", self.figure, self.op.text(), self.bound)
    }
}

#[derive(Debug, thiserror::Error, PartialEq)]
pub(crate) enum CriteriaError {
    #[error("--criteria: longer than {MAX_TEXT} characters")]
    TooLong,
    #[error("--criteria: more than {MAX_CRITERIA} criteria")]
    TooMany,
    #[error("--criteria: `{0}` has no comparison (use <=, <, >=, > or ==, e.g. late_torques<=0)")]
    NoOperator(String),
    #[error("--criteria: `{0}`: the figure name is empty or not a dotted name of letters, digits and _")]
    BadFigure(String),
    #[error("--criteria: `{0}`: the bound is not a finite number")]
    BadBound(String),
    #[error("--criteria: `{0}`: the bound is too small to be told from 0 (below 1e-300)")]
    BoundUnderflows(String),
    #[error("--criteria: an empty item (no criterion at all, a doubled or trailing comma, or an unset variable): give figure OP bound, e.g. late_torques<=0")]
    Empty,
}

/// Parses the comma-separated list (before any process starts).
pub(crate) fn parse(text: &str) -> Result<Vec<Criterion>, CriteriaError> {
    if text.len() > MAX_TEXT {
        return Err(CriteriaError::TooLong);
    }
    let items: Vec<&str> = text.split(',').map(str::trim).collect();
    // an empty list passes everything: a check that was asked for must check something
    if items.iter().any(|s| s.is_empty()) {
        return Err(CriteriaError::Empty);
    }
    if items.len() > MAX_CRITERIA {
        return Err(CriteriaError::TooMany);
    }
    items.into_iter().map(parse_one).collect()
}

fn parse_one(item: &str) -> Result<Criterion, CriteriaError> {
    // two-character operators first, so `<=` is not read as `<` then `=...`
    let ops = [("<=", Op::Le), (">=", Op::Ge), ("==", Op::Eq), ("<", Op::Lt), (">", Op::Gt)];
    let (at, text, op) = ops.iter().find_map(|(t, op)| item.find(t).map(|at| (at, *t, *op))).ok_or_else(|| CriteriaError::NoOperator(item.into()))?;
    let (figure, bound) = (item[..at].trim(), item[at + text.len()..].trim());
    let name_ok = |s: &str| !s.is_empty() && s.chars().all(|c| c.is_ascii_alphanumeric() || c == '_');
    if !figure.split('.').all(name_ok) {
        return Err(CriteriaError::BadFigure(item.into()));
    }
    let text = bound;
    let bound: f64 = bound.parse().ok().filter(|b: &f64| b.is_finite()).ok_or_else(|| CriteriaError::BadBound(item.into()))?;
    // 1e-400 reads as 0: the criterion would not be the one written
    let written_zero = text.split(['e', 'E']).next().unwrap_or("").chars().all(|c| !c.is_ascii_digit() || c == '0');
    if (bound != 0.0 && bound.abs() < 1e-300) || (bound == 0.0 && !written_zero) {
        return Err(CriteriaError::BoundUnderflows(item.into()));
    }
    Ok(Criterion { figure: figure.into(), op, bound })
}

/// One criterion's outcome: the value found (None: the run has no such number) and the verdict.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct Verdict {
    pub criterion: Criterion,
    pub value: Option<f64>,
    pub pass: bool,
}

/// Looks each figure up in the summary, then in the timing, and judges it.
pub(crate) fn judge(criteria: &[Criterion], summary: &Value, timing: &Value) -> Vec<Verdict> {
    criteria
        .iter()
        .map(|c| {
            let pointer = format!("/{}", c.figure.replace('.', "/"));
            // a yes/no figure (plant_final_answered) compares as 1 or 0
            let number = |v: &Value| v.as_f64().or_else(|| v.as_bool().map(|b| f64::from(u8::from(b))));
            let value = summary.pointer(&pointer).or_else(|| timing.pointer(&pointer)).and_then(number);
            Verdict { criterion: c.clone(), value, pass: value.is_some_and(|v| c.op.holds(v, c.bound)) }
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn parses_the_documented_example_and_every_operator() -> Result<(), CriteriaError> {
        let c = parse("late_torques<=0, round_trip_us.p99<=500,x>1e-3,y>=-2,z<7,w==1").unwrap();
        assert_eq!(c.len(), 6);
        assert_eq!(c[0], Criterion { figure: "late_torques".into(), op: Op::Le, bound: 0.0 });
        assert_eq!(c[1], Criterion { figure: "round_trip_us.p99".into(), op: Op::Le, bound: 500.0 });
        assert_eq!((c[2].op, c[2].bound), (Op::Gt, 1e-3));
        assert_eq!((c[3].op, c[3].bound), (Op::Ge, -2.0));
        assert_eq!((c[4].op, c[5].op), (Op::Lt, Op::Eq));
        assert_eq!(c[1].to_string(), "round_trip_us.p99<=500");
        assert_eq!(parse("a<=0.0e-5,b>=-0")?.iter().map(|c| c.bound).collect::<Vec<_>>(), [0.0, 0.0]);
        Ok(())
    }

    #[test]
    fn refuses_malformed_criteria_naming_the_item() {
        assert_eq!(parse("late_torques=0"), Err(CriteriaError::NoOperator("late_torques=0".into())));
        assert_eq!(parse("<=3"), Err(CriteriaError::BadFigure("<=3".into())));
        assert_eq!(parse("a..b<=3"), Err(CriteriaError::BadFigure("a..b<=3".into())));
        assert_eq!(parse("a b<=3"), Err(CriteriaError::BadFigure("a b<=3".into())));
        for bad in ["a<=", "a<=x", "a<=nan", "a<=inf", "a<=<=1"] {
            assert_eq!(parse(bad), Err(CriteriaError::BadBound(bad.into())), "{bad}");
        }
        assert_eq!(parse(&["a<=1"; 65].join(",")), Err(CriteriaError::TooMany));
        // nothing to check is not a pass
        for empty in ["", " ", ",", "a<=0,,a<=0", "a<=0,"] {
            assert_eq!(parse(empty), Err(CriteriaError::Empty), "{empty:?}");
        }
        // a bound that reads as another number is not the criterion written
        for tiny in ["a<=1e-400", "a<=5e-324", "a>=-1e-301"] {
            assert_eq!(parse(tiny), Err(CriteriaError::BoundUnderflows(tiny.into())), "{tiny}");
        }
        assert_eq!(parse(&"a".repeat(5000)), Err(CriteriaError::TooLong));
        assert!(CriteriaError::NoOperator("x".into()).to_string().starts_with("--criteria: "));
    }

    #[test]
    fn judges_from_the_summary_then_the_timing_and_fails_what_is_missing() {
        let summary = json!({"late_torques": 0, "faults": {"watchdog_trips": 2}, "name": "x", "answered": true});
        let timing = json!({"round_trip_us": {"p99": 480.5}});
        let c = parse("late_torques<=0,faults.watchdog_trips<2,round_trip_us.p99<=500,round_trip_us.p99>500,nope<=1,name<=1,answered==1").unwrap();
        let v = judge(&c, &summary, &timing);
        assert_eq!(v.iter().map(|v| v.pass).collect::<Vec<_>>(), [true, false, true, false, false, false, true]);
        assert_eq!(v[2].value, Some(480.5));
        assert_eq!((v[4].value, v[5].value), (None, None));
    }
}

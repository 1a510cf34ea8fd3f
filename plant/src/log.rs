//! The plant's per-step record (`plant.csv`), written and flushed row by row.

use std::io::{self, Write};

use runtime::files::RowWrite;

use shared::checks::Rejection;
use shared::contract::{state_flags, verdict};
use runtime::faults::FaultKind;

use crate::counts::{Counters, PlantFaults};

/// Columns of `plant.csv`. One row per period the plant integrated, plus the final sample.
///
/// * `seq`, `t`: sample index and plant time `seq * T` (s).
/// * `x, y, phi, v, omega`: the state measured at the start of the period (what was published;
///   for `skipped` rows, what would have been), in the one float format of every CSV
///   (see `shared::records`).
/// * `u1, u2`: the input applied over the period (N m); on the `final` row, the controller's
///   answer to the final sample (logged, not applied).
/// * `held`: 1 when no valid torque was there by the deadline, so the plant supplied `u`: its
///   hold policy, or the safe-state input when `safe_state` is 1.
/// * `torque`: `ok`, `late` (no answer by the deadline), `controller_gone` (no answer, and
///   no live controller), `rejected_nan`, `rejected_out_of_range` (`||u|| > u_max`),
///   `rejected_contract`, `open_loop` (the answer says the controller rejected the state, so
///   it was not computed from it: not applied, a period without a valid torque), `skipped`
///   (overrun: period not published), `interrupted` (stop requested while waiting), `final`,
///   `final_missing`.
/// * `round_trip_us`: publish stamp of the state to reception of its torque (empty if none,
///   and on the `final` row, whose answer is an acknowledgement without a control step).
/// * `wakeup_jitter_us`: realtime only: wake-up minus scheduled period start.
/// * `flags`: the state sample's flag word (see `shared::contract::state_flags`).
/// * `verdict`: the controller's verdict word of the torque received (empty if none).
/// * `safe_state`: 1 when the watchdog's safe-state input was applied over the period.
/// * `fault`: the fault this plant injected into the period's state sample (`drop`, `delay`,
///   `nan`, `stall`), empty if none.
/// * `controller_run`: `controller_run_id` of the torque received, written as in every JSON
///   (`0x` and 16 hex digits; empty if none), so the answers of a restarted controller can be
///   told apart.
/// * `flag_names`: the names of the bits set in `flags`, `|`-separated (`final|lockstep`).
/// * `verdict_name`: `verdict` by name: its cause, then `|fallback` when that bit is set
///   (`budget_exceeded|fallback`; empty if no torque was received).
/// * `state_mono_ns`: CLOCK_MONOTONIC (ns) when the period's state sample was published (a
///   dropped one: when it would have been; empty for a skipped period), the sample's
///   `send_mono_ns`: the stamp to align with a rig's logs and with the controller's
///   `state_recv_mono_ns` on the same host.
pub use shared::records::PLANT_CSV_HEADER;

/// What happened to the torque of one period.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TorqueStatus {
    Ok,
    Late,
    ControllerGone,
    Rejected(Rejection),
    Skipped,
    Interrupted,
    Final,
    FinalMissing,
    /// An answer not computed from the state (verdict `BAD_STATE`): not applied.
    OpenLoop,
}

impl TorqueStatus {
    pub fn name(&self) -> &'static str {
        match self {
            TorqueStatus::Ok => "ok",
            TorqueStatus::Late => "late",
            TorqueStatus::ControllerGone => "controller_gone",
            TorqueStatus::Rejected(r) => crate::torque::rejection_status(*r),
            TorqueStatus::Skipped => "skipped",
            TorqueStatus::Interrupted => "interrupted",
            TorqueStatus::Final => "final",
            TorqueStatus::FinalMissing => "final_missing",
            TorqueStatus::OpenLoop => "open_loop",
        }
    }
}

/// One row of `plant.csv`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepRow {
    pub seq: u64,
    pub t: f64,
    pub z: [f64; 5],
    pub u: [f64; 2],
    pub held: bool,
    pub torque: TorqueStatus,
    pub round_trip_ns: Option<u64>,
    pub wakeup_jitter_ns: Option<u64>,
    pub flags: u32,
    pub verdict: Option<u32>,
    pub safe_state: bool,
    pub fault: Option<FaultKind>,
    pub controller_run: Option<u64>,
    pub state_mono_ns: Option<u64>,
}

/// Where the run is, handed to [`RowSink::checkpoint`] every [`CHECKPOINT_PERIODS`] periods.
#[derive(Debug, Clone, Copy)]
pub struct Checkpoint<'a> {
    pub counters: &'a Counters,
    pub faults: &'a PlantFaults,
    /// Next sample to serve, and the state it will be taken from.
    pub next_seq: u64,
    pub z: [f64; 5],
}

/// How often the loop offers a checkpoint (periods): the one figure both processes use.
pub use shared::records::CHECKPOINT_PERIODS;

/// Name of an injected fault (CSV `fault` column).
pub fn fault_name(f: FaultKind) -> &'static str {
    match f {
        FaultKind::Drop => "drop",
        FaultKind::Delay => "delay",
        FaultKind::Nan => "nan",
        FaultKind::Stall => "stall",
        FaultKind::Exit => "exit",
    }
}

/// A logged period: sequence number, plant time, the state at its start, the input applied
/// over it.
pub type LoggedPeriod = (u64, f64, [f64; 5], [f64; 2]);

/// Whether a logged period can be resumed by a run of `steps` periods of `period_s` under
/// `safety`: its period inside the run, its time that period's, its state inside the envelope
/// (a resumed plant outside it would sit in the safe state). `Err` says which is not.
pub fn check_resumable(p: &LoggedPeriod, steps: u64, period_s: f64, safety: &shared::config::SafetyConfig) -> Result<(), String> {
    let (seq, t, z, _) = *p;
    if seq >= steps {
        return Err(format!("its last period, seq {seq}, is not one of this run's {steps} periods (a file of another run, or damaged)"));
    }
    if !shared::checks::time_matches_seq(t, seq, period_s) {
        return Err(format!("its last period, seq {seq}, has plant time {t} s, not seq x simulation.period_s ({} s): a file of another configuration, or damaged", seq as f64 * period_s));
    }
    if !shared::checks::in_envelope(&z, safety) {
        return Err(format!("its last state {z:?} (seq {seq}) lies outside the safety envelope (safety.max_position_m, max_speed_m_s, max_turn_rate_rad_s); not a state to resume from"));
    }
    Ok(())
}

/// The last integrated period of a `plant.csv` (e.g. of a killed plant).
/// Rows that are not complete (no trailing newline, wrong arity) and the final sample's row are
/// ignored; the last complete row must hold numbers (finite, seq an integer), else the file
/// is damaged. `Err` names what is wrong with the file.
pub fn last_period(text: &str) -> Result<Option<LoggedPeriod>, String> {
    let mut lines = text.split_inclusive('\n');
    match lines.next() {
        Some(h) if h.trim_end() == PLANT_CSV_HEADER => {}
        Some(h) => return Err(format!("not a plant.csv of this version (header {:?})", h.trim_end())),
        None => return Err("empty file".into()),
    }
    let n = PLANT_CSV_HEADER.split(',').count();
    let mut last = None;
    for line in lines {
        let Some(line) = line.strip_suffix('\n') else { break };
        let f: Vec<&str> = line.split(',').collect();
        if f.len() != n || matches!(f[10], "final" | "final_missing") {
            continue;
        }
        last = Some(line);
    }
    let Some(line) = last else { return Ok(None) };
    // a complete row the plant wrote holds finite numbers: anything else is damage, not a
    // row to pass over (the one before it would then be run a second time)
    let f: Vec<&str> = line.split(',').collect();
    let num = |i: usize| f[i].parse::<f64>().ok().filter(|v| v.is_finite());
    match (f[0].parse::<u64>(), num(1), num(2), num(3), num(4), num(5), num(6), num(7), num(8)) {
        (Ok(seq), Some(t), Some(x), Some(y), Some(phi), Some(v), Some(w), Some(u1), Some(u2)) => Ok(Some((seq, t, [x, y, phi, v, w], [u1, u2]))),
        _ => Err(format!("its last row holds a value that is not a finite number (seq, t, state or input; damaged): {line:?}")),
    }
}

/// Where the loop hands each row as soon as the period is done.
pub trait RowSink {
    fn row(&mut self, row: &StepRow) -> io::Result<()>;

    /// Offered every [`CHECKPOINT_PERIODS`] periods (the binary rewrites `summary.json`, so a
    /// plant killed later still leaves a recent, parseable one). Its allocations are not
    /// counted in the loop's hot path.
    fn checkpoint(&mut self, _c: &Checkpoint<'_>) -> io::Result<()> {
        Ok(())
    }
}

/// Rows kept in memory (tests).
impl RowSink for Vec<StepRow> {
    fn row(&mut self, row: &StepRow) -> io::Result<()> {
        self.push(*row);
        Ok(())
    }
}

/// `plant.csv` writer: each row is formatted into a reused buffer (no allocation once it has
/// grown to a row's length) and handed over whole, so a crash of either process, or a full
/// disk ([`runtime::files::RowFile`]), leaves every row on disk complete.
pub struct CsvLog<W: RowWrite> {
    w: W,
    line: Vec<u8>,
}

impl<W: RowWrite> CsvLog<W> {
    /// Writes the header (a [`RowFile`](runtime::files::RowFile) already holds it: pass
    /// `header: false`).
    pub fn new(mut w: W, header: bool) -> io::Result<Self> {
        if header {
            w.write_row(format!("{PLANT_CSV_HEADER}\n").as_bytes())?;
        }
        // 7 numbers of at most 24 characters (`shared::records::Float`) and the rest
        Ok(CsvLog { w, line: Vec::with_capacity(1024) })
    }

    pub fn into_inner(self) -> W {
        self.w
    }
}

fn us(w: &mut impl Write, ns: Option<u64>) -> io::Result<()> {
    match ns {
        Some(ns) => write!(w, "{}.{:03},", ns / 1000, ns % 1000),
        None => write!(w, ","),
    }
}

fn format_row(w: &mut impl Write, r: &StepRow) -> io::Result<()> {
    write!(w, "{},{:.6},", r.seq, r.t)?;
    for &v in r.z.iter().chain(r.u.iter()) {
        write!(w, "{},", shared::records::Float(v))?;
    }
    write!(w, "{},{},", u8::from(r.held), r.torque.name())?;
    us(w, r.round_trip_ns)?;
    us(w, r.wakeup_jitter_ns)?;
    write!(w, "{},", r.flags)?;
    match r.verdict {
        Some(v) => write!(w, "{v},")?,
        None => write!(w, ",")?,
    }
    write!(w, "{},{},", u8::from(r.safe_state), r.fault.map_or("", fault_name))?;
    if let Some(id) = r.controller_run {
        write!(w, "{}", shared::records::RunIdHex(id))?;
    }
    // the same flag word and verdict by name, for a reader without the contract at hand
    write!(w, ",")?;
    for (i, name) in state_flags::names(r.flags).enumerate() {
        write!(w, "{}{name}", if i > 0 { "|" } else { "" })?;
    }
    match r.verdict {
        Some(v) => write!(w, ",{}{}", verdict::cause_name(v), if v & verdict::FALLBACK != 0 { "|fallback" } else { "" })?,
        None => write!(w, ",")?,
    }
    match r.state_mono_ns {
        Some(ns) => writeln!(w, ",{ns}"),
        None => writeln!(w, ","),
    }
}

impl<W: RowWrite> RowSink for CsvLog<W> {
    fn row(&mut self, r: &StepRow) -> io::Result<()> {
        self.line.clear();
        format_row(&mut self.line, r)?;
        self.w.write_row(&self.line)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn last_period_skips_final_and_partial_rows() {
        let mut log = CsvLog::new(Vec::new(), true).unwrap();
        let row = StepRow {
            seq: 4,
            t: 0.4,
            z: [1.0, 2.0, 0.5, 0.25, -0.125],
            u: [3.0, -1.0],
            held: false,
            torque: TorqueStatus::Ok,
            round_trip_ns: Some(10),
            wakeup_jitter_ns: None,
            flags: 0,
            verdict: Some(0),
            safe_state: false,
            fault: None,
            controller_run: Some(1),
            state_mono_ns: Some(123),
        };
        log.row(&row).unwrap();
        log.row(&StepRow { seq: 5, z: [9.0; 5], torque: TorqueStatus::Final, ..row }).unwrap();
        let mut text = String::from_utf8(log.into_inner()).unwrap();
        text.push_str("6,0.6,1e0,2e0"); // cut mid-row by a kill
        assert_eq!(last_period(&text).unwrap(), Some((4, 0.4, row.z, row.u)));
        assert_eq!(last_period(&(PLANT_CSV_HEADER.to_string() + "\n")).unwrap(), None);
        assert!(last_period("a,b\n").is_err());
        // a complete last row with a number that is not one: damage, not a row to pass over
        for bad in ["nan", "inf", "x"] {
            let rows: Vec<&str> = text.lines().collect();
            let mut row4: Vec<&str> = rows[1].split(',').collect();
            row4[1] = bad; // the plant time
            let damaged = format!("{}\n{}\n", rows[0], row4.join(","));
            let e = last_period(&damaged).unwrap_err();
            assert!(e.contains("not a finite number"), "{bad}: {e}");
        }
    }

    #[test]
    fn a_point_to_resume_from_is_inside_the_run_its_period_and_the_envelope() {
        let safety = shared::config::Config::default().safety;
        let ok = (9, 0.9, [1.0, 2.0, 0.5, 0.25, -0.125], [3.0, -1.0]);
        assert_eq!(check_resumable(&ok, 200, 0.1, &safety), Ok(()));
        let bad = |p: LoggedPeriod, words: &str| {
            let e = check_resumable(&p, 200, 0.1, &safety).unwrap_err();
            assert!(e.contains(words), "{p:?}: {e}");
        };
        bad((u64::MAX, 0.9, ok.2, ok.3), "not one of this run's 200 periods");
        bad((200, 20.0, ok.2, ok.3), "not one of this run's 200 periods");
        bad((9, 55.5, ok.2, ok.3), "plant time 55.5");
        bad((9, -0.0001 - 0.9, ok.2, ok.3), "plant time");
        bad((9, 0.9, [1e300, 2.0, 0.5, 0.25, -0.125], ok.3), "outside the safety envelope");
        bad((9, 0.9, [1.0, 2.0, 0.5, 1000.0, -0.125], ok.3), "outside the safety envelope");
    }

    #[test]
    fn rows_have_the_header_arity_and_round_trip_exactly() {
        let mut log = CsvLog::new(Vec::new(), true).unwrap();
        let z = [4.0, 2.0, -std::f64::consts::FRAC_PI_3, 1e-300, -0.1];
        let row = StepRow {
            seq: 12,
            t: 1.2000000000000002,
            z,
            u: [3.5, -0.25],
            held: false,
            torque: TorqueStatus::Ok,
            round_trip_ns: Some(12_345),
            wakeup_jitter_ns: None,
            flags: 16,
            verdict: Some(0),
            safe_state: false,
            fault: None,
            controller_run: Some(0xabc),
            state_mono_ns: Some(987_654_321),
        };
        log.row(&row).unwrap();
        log.row(&StepRow {
            held: true,
            torque: TorqueStatus::Late,
            round_trip_ns: None,
            verdict: None,
            safe_state: true,
            fault: Some(FaultKind::Nan),
            controller_run: None,
            state_mono_ns: None,
            ..row
        })
        .unwrap();
        log.row(&StepRow { torque: TorqueStatus::Rejected(Rejection::OutOfRange), ..row }).unwrap();
        let text = String::from_utf8(log.into_inner()).unwrap();
        let lines: Vec<&str> = text.lines().collect();
        assert_eq!(lines[0], PLANT_CSV_HEADER);
        let n = PLANT_CSV_HEADER.split(',').count();
        for l in &lines[1..] {
            assert_eq!(l.split(',').count(), n, "{l}");
        }
        let f: Vec<&str> = lines[1].split(',').collect();
        for (i, v) in z.iter().enumerate() {
            assert_eq!(f[2 + i].parse::<f64>().unwrap().to_bits(), v.to_bits());
        }
        assert_eq!(f[11], "12.345");
        assert_eq!(f[10], "ok");
        let g: Vec<&str> = lines[2].split(',').collect();
        assert_eq!((g[9], g[10], g[11], g[14], g[15], g[16], g[17]), ("1", "late", "", "", "1", "nan", ""));
        assert_eq!((f[15], f[16], f[17]), ("0", "", "0x0000000000000abc"));
        assert_eq!((f[13], f[18], f[19]), ("16", "lockstep", "on_time"));
        assert_eq!((g[18], g[19]), ("lockstep", ""));
        assert_eq!((f[20], g[20]), ("987654321", ""));
        assert_eq!(lines[3].split(',').nth(10), Some("rejected_out_of_range"));
        let mut log = CsvLog::new(Vec::new(), true).unwrap();
        log.row(&StepRow { flags: state_flags::FINAL | state_flags::ABORTED | state_flags::LOCKSTEP, verdict: Some(verdict::BUDGET_EXCEEDED | verdict::FALLBACK), ..row }).unwrap();
        let text = String::from_utf8(log.into_inner()).unwrap();
        let h: Vec<&str> = text.lines().nth(1).unwrap().split(',').collect();
        assert_eq!((h[14], h[18], h[19]), ("257", "final|lockstep|aborted", "budget_exceeded|fallback"));
    }
}

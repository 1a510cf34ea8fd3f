//! Where a run came from, for the records people attach to a test: the host, its CPU and
//! kernel (and whether the kernel is PREEMPT_RT), the git commit the binary was built from,
//! the command line and the start time. Read once at start, never on the loop's path.

use std::io::Read;
use std::time::SystemTime;

use serde::Serialize;

/// The git commit of the build (`-dirty` when tracked files differed from it), "unknown"
/// outside a git checkout.
pub const GIT_COMMIT: &str = env!("LABMATE_GIT_COMMIT");

/// A run's provenance (the `provenance` object of a summary).
#[derive(Debug, Clone, PartialEq, Eq, Serialize)]
pub struct Provenance {
    pub host: String,
    pub machine: String,
    /// `sysname release version`, as `uname -srv` prints it.
    pub kernel: String,
    /// PREEMPT_RT kernel: `/sys/kernel/realtime` is 1, or the version string says PREEMPT_RT.
    pub preempt_rt: bool,
    pub cpu_model: String,
    pub cpus_online: usize,
    pub git_commit: String,
    /// The tool that wrote the record and its version, e.g. `rehearse 0.1.0`.
    pub tool: String,
    pub command_line: String,
    /// Start of the run, RFC 3339 UTC to the second.
    pub started_utc: String,
    pub pid: u32,
}

impl Provenance {
    /// Reads the machine's side now; `tool` names the writer, `argv` is its command line.
    pub fn collect(tool: &str, argv: &[String], started: SystemTime) -> Provenance {
        let u = Uname::read();
        Provenance {
            host: u.nodename.clone(),
            machine: u.machine.clone(),
            kernel: format!("{} {} {}", u.sysname, u.release, u.version),
            preempt_rt: read_small("/sys/kernel/realtime").is_some_and(|s| s.trim() == "1") || u.version.contains("PREEMPT_RT"),
            cpu_model: read_small("/proc/cpuinfo").as_deref().and_then(cpu_model).unwrap_or_else(|| "unknown".into()),
            cpus_online: std::thread::available_parallelism().map_or(0, |n| n.get()),
            git_commit: GIT_COMMIT.into(),
            tool: tool.into(),
            command_line: command_line(argv),
            started_utc: humantime::format_rfc3339_seconds(started).to_string(),
            pid: std::process::id(),
        }
    }

    /// The same as a Markdown table (two columns: what, value).
    pub fn markdown_table(&self) -> String {
        let rows = [
            ("host", self.host.clone()),
            ("machine", self.machine.clone()),
            ("CPU", format!("{} ({} online)", self.cpu_model, self.cpus_online)),
            ("kernel", self.kernel.clone()),
            ("PREEMPT_RT", if self.preempt_rt { "yes" } else { "no" }.into()),
            ("git commit", self.git_commit.clone()),
            ("tool", self.tool.clone()),
            ("command line", format!("`{}`", self.command_line.replace('`', "'"))),
            ("started (UTC)", self.started_utc.clone()),
            ("pid", self.pid.to_string()),
        ];
        let mut t = String::from("| what | value |\n| --- | --- |\n");
        for (k, v) in rows {
            t.push_str(&format!("| {k} | {} |\n", v.replace('|', "\\|").replace('\n', " ")));
        }
        t
    }
}

/// `uname(2)`'s fields as text (empty when the call fails).
#[derive(Debug, Clone, Default)]
pub struct Uname {
    pub sysname: String,
    pub nodename: String,
    pub release: String,
    pub version: String,
    pub machine: String,
}

impl Uname {
    pub fn read() -> Uname {
        // SAFETY: utsname is plain data; uname fills it or fails.
        let u = unsafe {
            let mut u: libc::utsname = std::mem::zeroed();
            if libc::uname(&mut u) != 0 {
                return Uname::default();
            }
            u
        };
        let text = |field: &[libc::c_char]| {
            let bytes: Vec<u8> = field.iter().take_while(|c| **c != 0).map(|c| *c as u8).collect();
            String::from_utf8_lossy(&bytes).into_owned()
        };
        Uname { sysname: text(&u.sysname), nodename: text(&u.nodename), release: text(&u.release), version: text(&u.version), machine: text(&u.machine) }
    }
}

/// A command line as one string, each argument quoted for a POSIX shell when it needs it.
/// This process's arguments as text (a non-UTF-8 byte as U+FFFD: for records, never a panic
/// as `std::env::args` would).
pub fn argv() -> Vec<String> {
    std::env::args_os().map(|a| a.to_string_lossy().into_owned()).collect()
}

pub fn command_line(args: &[String]) -> String {
    let quote = |a: &String| {
        if !a.is_empty() && a.chars().all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@".contains(c)) {
            a.clone()
        } else {
            format!("'{}'", a.replace('\'', r"'\''"))
        }
    };
    args.iter().map(quote).collect::<Vec<_>>().join(" ")
}

/// The first `model name` of a /proc/cpuinfo text.
fn cpu_model(cpuinfo: &str) -> Option<String> {
    cpuinfo.lines().find(|l| l.starts_with("model name")).and_then(|l| l.split_once(':')).map(|(_, v)| v.trim().to_string())
}

/// A small kernel file (at most 1 MiB read), None when absent or unreadable.
fn read_small(path: &str) -> Option<String> {
    let mut s = String::new();
    std::fs::File::open(path).ok()?.take(1 << 20).read_to_string(&mut s).ok()?;
    Some(s)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quotes_what_a_shell_would_split_or_expand() {
        let argv: Vec<String> = ["rehearse", "--criteria", "late_torques<=0,round_trip_us.p99<=500", "--out", "a b", "it's"].map(String::from).to_vec();
        assert_eq!(command_line(&argv), r"rehearse --criteria 'late_torques<=0,round_trip_us.p99<=500' --out 'a b' 'it'\''s'");
    }

    #[test]
    fn cpu_model_is_the_first_model_name() {
        let info = "processor\t: 0\nvendor_id\t: X\nmodel name\t: Some CPU @ 2.0GHz\n\nprocessor\t: 1\nmodel name\t: Other\n";
        assert_eq!(cpu_model(info).as_deref(), Some("Some CPU @ 2.0GHz"));
        assert_eq!(cpu_model("processor : 0\n"), None);
    }

    #[test]
    fn collected_provenance_describes_this_machine_and_escapes_its_table() {
        let started = SystemTime::UNIX_EPOCH + std::time::Duration::from_secs(1_797_654_321);
        let p = Provenance::collect("test 1", &["a|b".to_string()], started);
        assert_eq!(p.started_utc, "2026-12-19T04:25:21Z");
        assert_eq!(p.pid, std::process::id());
        assert!(p.kernel.starts_with("Linux "), "{}", p.kernel);
        assert!(p.cpus_online >= 1);
        assert!(!p.git_commit.is_empty());
        let t = p.markdown_table();
        assert!(t.contains("| command line | `'a\\|b'` |"), "{t}");
        assert_eq!(t.lines().count(), 12, "header, rule and ten rows");
        let j = serde_json::to_value(&p).unwrap();
        assert_eq!(j["preempt_rt"], serde_json::json!(p.preempt_rt));
    }
}

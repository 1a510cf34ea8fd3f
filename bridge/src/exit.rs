//! The bridge's exit codes, in one place: the binary exits with these, `--help` lists them
//! (`runtime::cli::EXIT_CODES`, with the other binaries' meanings: 3 "no peer" is theirs, so a
//! refused peer is 6), and the systemd unit's `RestartPreventExitStatus` names the ones a
//! restart cannot mend.

/// How a bridge process ends.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Exit {
    /// Stopped by SIGINT/SIGTERM/SIGHUP or `--max-runtime-s`; `gen-certs` done.
    Stopped = 0,
    /// Any other failure (Zenoh could not start, a local endpoint could not be made, ...).
    Failed = 1,
    /// Bad arguments or unusable files (certificates, keys, `--out`): the message names the
    /// option. Nothing was started.
    BadArguments = 2,
    /// The peer speaks another sample contract.
    RefusedPeer = 6,
}

impl Exit {
    pub fn code(self) -> i32 {
        self as i32
    }
}

//! Named choices: the enumerated values of the configuration and of the command lines, each
//! spelled once. [`named_choice!`] writes the enum with its names; the TOML (serde), `--help`
//! value lists and parsers of every binary (`runtime::cli::choice`) and the launcher's
//! checks all read them from [`Choice::ALL`], so a name cannot differ between them.

use crate::model::Input;

/// A name that is none of a choice's names.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("'{given}' is not one of {names}")]
pub struct UnknownChoice {
    pub given: String,
    /// The accepted names, comma-separated.
    pub names: String,
}

/// An enumerated value with one name per variant.
pub trait Choice: Copy + PartialEq + Send + Sync + 'static {
    /// Every variant, in the order `--help` lists them.
    const ALL: &'static [Self];

    /// The one spelling of this value (TOML, command line, JSON, CSV labels).
    fn name(&self) -> &'static str;

    /// The variant called `s`, or an error listing the names.
    fn parse(s: &str) -> Result<Self, UnknownChoice> {
        Self::ALL.iter().copied().find(|c| c.name() == s).ok_or_else(|| UnknownChoice {
            given: s.to_string(),
            names: Self::ALL.iter().map(|c| c.name()).collect::<Vec<_>>().join(", "),
        })
    }
}

/// An enum of named unit variants: derives serde with exactly these names, and implements
/// [`Choice`], an inherent `name()`, `Display` and `FromStr` from them.
macro_rules! named_choice {
    ($(#[$meta:meta])* pub enum $ty:ident { $($(#[$vmeta:meta])* $var:ident = $name:literal,)+ }) => {
        $(#[$meta])*
        #[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
        pub enum $ty {
            $($(#[$vmeta])* #[serde(rename = $name)] $var,)+
        }

        impl $crate::choice::Choice for $ty {
            const ALL: &'static [Self] = &[$($ty::$var,)+];
            fn name(&self) -> &'static str {
                match self {
                    $($ty::$var => $name,)+
                }
            }
        }

        impl $ty {
            /// The one spelling of this value ([`Choice::name`](crate::choice::Choice::name)).
            pub fn name(&self) -> &'static str {
                <Self as $crate::choice::Choice>::name(self)
            }
        }

        impl std::fmt::Display for $ty {
            fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
                f.write_str(self.name())
            }
        }

        impl std::str::FromStr for $ty {
            type Err = $crate::choice::UnknownChoice;
            fn from_str(s: &str) -> Result<Self, $crate::choice::UnknownChoice> {
                <Self as $crate::choice::Choice>::parse(s)
            }
        }
    };
}
pub(crate) use named_choice;

named_choice! {
    /// Which solver the online law uses.
    pub enum SolverKind {
        /// clarabel with PSD cones, solver object reused across steps (the reference solver).
        Clarabel = "clarabel",
        /// clarabel, set up anew every step (for comparison).
        ClarabelRebuild = "clarabel-rebuild",
        /// The structure-exploiting interior-point method of `lmi::ipm` (26 x 26 Schur complement).
        Ipm = "ipm",
    }
}

named_choice! {
    /// When the online law's gain is computed.
    pub enum GainUpdate {
        /// Solve at every step before answering (the paper's law).
        Sync = "sync",
        /// Answer at once with the latest gain; a worker thread solves for the newest state.
        Async = "async",
        /// After each answer, solve the next step's problem for the state the nominal model
        /// predicts; apply that gain at the next step once it verifies on the measured state.
        Ahead = "ahead",
    }
}

named_choice! {
    /// Which control law answers each sample.
    pub enum LawKind {
        /// Solve the LMI problem at every step (the paper's law).
        Online = "online",
        /// Look the gain up in nested ellipsoids solved off line (Wan & Kothare 2003).
        OfflineTable = "offline-table",
    }
}

named_choice! {
    /// What the plant applies for a period without a valid torque (before its watchdog trips).
    pub enum HoldPolicy {
        /// Keep applying the last applied input.
        HoldLast = "hold-last",
        /// Apply zero torque.
        Zero = "zero",
    }
}

named_choice! {
    /// How the plant keeps time.
    pub enum LoopMode {
        /// Wait for the answer to each sample before integrating (deterministic: equals
        /// `controller offline`).
        Lockstep = "lockstep",
        /// Run on a wall-clock period; hold when the answer is late.
        Realtime = "realtime",
    }
}

named_choice! {
    /// How a process waits for the other's samples.
    pub enum WaitStrategy {
        /// Block on the event listener.
        Block = "block",
        /// Spin on the subscriber for --spin-us, then block (lowest latency, burns a core).
        Spin = "spin",
    }
}

impl HoldPolicy {
    /// The input to hold, given the one applied over the previous period.
    #[inline]
    pub fn input(&self, last_applied: Input) -> Input {
        match self {
            HoldPolicy::HoldLast => last_applied,
            HoldPolicy::Zero => Input::zeros(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn names_round_trip<T: Choice + std::fmt::Debug + serde::Serialize>() {
        for c in T::ALL {
            assert_eq!(T::parse(c.name()), Ok(*c));
            // serde writes the same name the command line takes
            assert_eq!(toml::Value::try_from(c).unwrap().as_str(), Some(c.name()));
        }
    }

    #[test]
    fn every_name_parses_back_and_serde_uses_it() {
        names_round_trip::<SolverKind>();
        names_round_trip::<GainUpdate>();
        names_round_trip::<LawKind>();
        names_round_trip::<HoldPolicy>();
        names_round_trip::<LoopMode>();
        names_round_trip::<WaitStrategy>();
        names_round_trip::<crate::config::Formulation>();
        names_round_trip::<crate::config::VertexSet>();
        names_round_trip::<crate::config::ReferenceKind>();
        names_round_trip::<crate::config::SafeState>();
    }

    #[test]
    fn an_unknown_name_is_refused_with_the_list() {
        assert_eq!(SolverKind::parse("IPM").unwrap_err().to_string(), "'IPM' is not one of clarabel, clarabel-rebuild, ipm");
    }
}

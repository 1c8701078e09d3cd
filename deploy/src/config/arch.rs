//! The seven conditioning architectures and the table of how each one reads the knobs.

use alloc::format;
use core::fmt;
use core::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::error::Error;

/// The seven conditioning architectures of the paper (Bauersfeld et al., ICRA 2023, Sec.
/// III-B.2, Fig. 2; docs/DESIGN.md section 2).
///
/// Parsed from and printed as the paper's names; serde (a file's `config`) uses the same
/// strings. How each one wires the conditioning in is its [`Wiring`] ([`Architecture::wiring`]).
///
/// ```
/// use ucnc_deploy::Architecture;
/// let a: Architecture = "film*-c".parse().unwrap();
/// assert_eq!(a, Architecture::FilmStarC);
/// assert_eq!(a.to_string(), "film*-c");
/// ```
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize)]
pub enum Architecture {
    /// `fixed`: a plain MLP that ignores the conditioning (trained for one value).
    #[serde(rename = "fixed")]
    Fixed,
    /// `naive-c`: continuous-encoded conditioning concatenated to the observation.
    #[serde(rename = "naive-c")]
    NaiveC,
    /// `naive-d`: one-hot conditioning concatenated to the observation.
    #[serde(rename = "naive-d")]
    NaiveD,
    /// `multihead-d`: shared trunk on the observation, one output head per (joint) bin.
    #[serde(rename = "multihead-d")]
    MultiheadD,
    /// `film-c`: FiLM between the hidden layers, generated from the continuous encoding.
    #[serde(rename = "film-c")]
    FilmC,
    /// `film*-c`: FiLM plus the continuous encoding concatenated to the input (the paper's pick).
    #[serde(rename = "film*-c")]
    FilmStarC,
    /// `film*-d`: FiLM* with the one-hot encoding.
    #[serde(rename = "film*-d")]
    FilmStarD,
}

/// The encoding `e(z)` of the raw knobs `z` that a network reads.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Encoding {
    /// `c(z)`: each range mapped onto `[-1, 1]`, `d` wide.
    Continuous,
    /// `h(z)`: one-hot bins per knob, concatenated, `K = sum K_i` wide.
    OneHot,
}

/// How an architecture reads the conditioning (one row of paper Fig. 2): the whole difference
/// between the seven networks `m = head(f(fc2(FiLM(f(fc1(u)), e))))`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct Wiring {
    /// The encoding `e(z)` the network sees; `None` for `fixed`, which ignores `z`.
    pub encoding: Option<Encoding>,
    /// Whether `e` is concatenated to the input of `fc1`, `u = [x, e]` (else `u = x`).
    pub concat: bool,
    /// Whether a FiLM layer modulates the first hidden layer, `h1' = (1 + g[..w]) h1 + g[w..]`
    /// with `g = G(e)`.
    pub film: bool,
    /// Whether the output is one head per joint bin of `z` (`multihead-d`) instead of one
    /// linear layer `out`.
    pub multihead: bool,
}

impl Architecture {
    /// All seven, in the paper's order.
    pub const ALL: [Architecture; 7] = [
        Architecture::Fixed,
        Architecture::NaiveC,
        Architecture::NaiveD,
        Architecture::MultiheadD,
        Architecture::FilmC,
        Architecture::FilmStarC,
        Architecture::FilmStarD,
    ];

    /// The paper's name (the name in files).
    pub fn name(&self) -> &'static str {
        match self {
            Architecture::Fixed => "fixed",
            Architecture::NaiveC => "naive-c",
            Architecture::NaiveD => "naive-d",
            Architecture::MultiheadD => "multihead-d",
            Architecture::FilmC => "film-c",
            Architecture::FilmStarC => "film*-c",
            Architecture::FilmStarD => "film*-d",
        }
    }

    /// How this architecture wires the conditioning in (paper Fig. 2).
    pub const fn wiring(&self) -> Wiring {
        use Encoding::{Continuous as C, OneHot as H};
        let (encoding, concat, film, multihead) = match self {
            Architecture::Fixed => (None, false, false, false),
            Architecture::NaiveC => (Some(C), true, false, false),
            Architecture::NaiveD => (Some(H), true, false, false),
            Architecture::MultiheadD => (Some(H), false, false, true),
            Architecture::FilmC => (Some(C), false, true, false),
            Architecture::FilmStarC => (Some(C), true, true, false),
            Architecture::FilmStarD => (Some(H), true, true, false),
        };
        Wiring {
            encoding,
            concat,
            film,
            multihead,
        }
    }

    /// Whether the conditioning is one-hot encoded (`-d` variants).
    pub fn is_discrete(&self) -> bool {
        self.wiring().encoding == Some(Encoding::OneHot)
    }

    /// Whether the network uses the conditioning at all (all but `fixed`).
    pub fn uses_conditioning(&self) -> bool {
        self.wiring().encoding.is_some()
    }

    /// Whether the encoded conditioning is concatenated to the network input, `u = [x, e]`
    /// (`naive-c`, `naive-d`, `film*-c`, `film*-d`; paper Fig. 2b, 2e).
    pub fn concatenates_conditioning(&self) -> bool {
        self.wiring().concat
    }

    /// Whether a FiLM layer modulates the first hidden layer from the encoded conditioning
    /// (`film-c`, `film*-c`, `film*-d`; paper Fig. 2d, 2e).
    pub fn has_film(&self) -> bool {
        self.wiring().film
    }
}

impl fmt::Display for Architecture {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for Architecture {
    type Err = Error;
    /// The paper's name, case and surrounding blanks ignored.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let t = s.trim();
        Architecture::ALL
            .into_iter()
            .find(|a| a.name().eq_ignore_ascii_case(t))
            .ok_or_else(|| {
                Error::InvalidConfig(format!(
                    "unknown architecture `{s}`; expected one of fixed, naive-c, naive-d, multihead-d, film-c, film*-c, film*-d"
                ))
            })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The wiring of paper Fig. 2, one row per architecture: (concatenates, FiLM, uses).
    #[test]
    fn architecture_facts_follow_the_paper_figure() {
        use Architecture::*;
        let table = [
            (Fixed, false, false, false),
            (NaiveC, true, false, true),
            (NaiveD, true, false, true),
            (MultiheadD, false, false, true),
            (FilmC, false, true, true),
            (FilmStarC, true, true, true),
            (FilmStarD, true, true, true),
        ];
        for (a, concat, film, uses) in table {
            assert_eq!(a.concatenates_conditioning(), concat, "{a}");
            assert_eq!(a.has_film(), film, "{a}");
            assert_eq!(a.uses_conditioning(), uses, "{a}");
            assert_eq!(a.wiring().multihead, a == MultiheadD, "{a}");
        }
    }

    #[test]
    fn names_round_trip() {
        for a in Architecture::ALL {
            assert_eq!(a.name().parse::<Architecture>().ok(), Some(a));
            let j = serde_json::to_string(&a).unwrap_or_default();
            assert_eq!(j, format!("\"{}\"", a.name()));
        }
        assert_eq!(
            " FILM*-C ".parse::<Architecture>().ok(),
            Some(Architecture::FilmStarC)
        );
        assert!("film".parse::<Architecture>().is_err());
    }
}

//! What `paper` and `plot` print: the table of the reproduced cases, the files written.

use std::fmt::Write;
use std::path::{Path, PathBuf};

use super::text;
use crate::commands::paper::PaperReport;

/// `paper`'s table: one row per taubar, then where the report is.
pub fn paper(r: &PaperReport, out: &Path) -> String {
    text(|o| {
        writeln!(
            o,
            "{:>6} {:>16} {:>12} {:>12} {:>14}  verdict",
            "taubar", "steady MSE", "rho aug", "rho worst", "Thm 1 lhs"
        )?;
        for c in &r.cases {
            let a = &c.analysis;
            writeln!(
                o,
                "{:>6} {:>16.4e} {:>12.6} {:>12.6} {:>14.6}  {}",
                c.taubar,
                c.summary.steady_state_mse,
                a.rho_augmented,
                a.rho_augmented_worst,
                a.theorem1.last().map(|p| p.lhs).unwrap_or(f64::NAN),
                if a.stable {
                    if a.agree {
                        "stable"
                    } else {
                        "stable; Theorem 1 disagrees on the worst case"
                    }
                } else {
                    "UNSTABLE"
                }
            )?;
        }
        writeln!(o, "report: {}", out.join("report.md").display())?;
        Ok(())
    })
}

/// `plot`'s lines: one `wrote FILE` per figure.
pub fn wrote(files: &[PathBuf]) -> String {
    text(|o| {
        for f in files {
            writeln!(o, "wrote {}", f.display())?;
        }
        Ok(())
    })
}

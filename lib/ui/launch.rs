//! What `launch`, `clean` and the supervisor role print: the deployment's summary (one domain,
//! several domains), the shared memory swept.

use std::fmt::Write;

use super::text;
use crate::ipc::cleanup::Sweep;
use crate::ipc::launch::{DomainReport, LaunchReport};
use crate::ipc::multihost::HostsReport;
use crate::ipc::summary::DeploymentSummary;

/// `launch --hosts K`: the domains, the comparison and the cross-domain hop.
pub fn hosts(r: &HostsReport) -> String {
    text(|o| {
        let j = &r.json;
        let s = &r.summary;
        writeln!(
            o,
            "deployment       {} sensors over {} domains (run {}), {} mode, {} steps, gains {}",
            s.n_sensors,
            j.domains.len(),
            j.run,
            s.mode.as_str(),
            s.steps,
            s.gains_method
        )?;
        for d in &j.domains {
            writeln!(
                o,
                "domain {:<9} sensors {:?}, zenoh {}, prefix {}, {}",
                d.host,
                d.sensors,
                d.endpoint,
                d.prefix.as_deref().unwrap_or("-"),
                d.status
            )?;
        }
        writeln!(o, "wall time        {:.3} s ({:.0} steps/s)", s.wall_s, s.steps_per_second)?;
        let e = &s.latency_us.estimate_to_emulator;
        writeln!(o, "in-host hop      sensor-node -> link emulator p50 {:.1} us, p99 {:.1} us", e.p50_us, e.p99_us)?;
        for b in &j.bridges {
            let c = &b["cross_domain_estimate_us"];
            writeln!(
                o,
                "cross-domain hop into {}: p50 {:.1} us, p99 {:.1} us ({} estimates)",
                b["host"].as_str().unwrap_or("?"),
                c["p50_us"].as_f64().unwrap_or(f64::NAN),
                c["p99_us"].as_f64().unwrap_or(f64::NAN),
                c["count"]
            )?;
            if let (Some(off), Some(rtt)) = (b["clock_offset_ns"].as_i64(), b["clock_rtt_ns"].as_u64()) {
                writeln!(
                    o,
                    "clock offset     of {} to the supervisor's domain {:.1} us (round trip {:.1} us)",
                    b["host"].as_str().unwrap_or("?"),
                    off as f64 / 1e3,
                    rtt as f64 / 1e3
                )?;
            }
        }
        match &j.verification {
            Some(v) if v.identical => writeln!(o, "in-process run   identical, byte for byte")?,
            Some(v) => writeln!(
                o,
                "in-process run   DIFFERENT: {}",
                v.files.iter().filter(|f| !f.identical).map(|f| f.file.as_str()).collect::<Vec<_>>().join(", ")
            )?,
            None => writeln!(o, "in-process run   not compared (--no-verify)")?,
        }
        writeln!(o, "files in         {} (each domain in {}/<host>)", r.out.display(), r.out.display())?;
        Ok(())
    })
}

/// `launch --deployment FILE --host NAME`: one domain; the full summary where the supervisor is.
pub fn domain(r: &DomainReport) -> String {
    match &r.summary {
        Some(s) => launch(&LaunchReport {
            prefix: r.prefix.clone(),
            summary: s.clone(),
            out: r.out.clone(),
            children: r.children.clone(),
            verification: r.verification.clone(),
        }),
        None => text(|o| {
            let names: Vec<String> = r.children.iter().map(|c| format!("{} [{}]", c.name, c.pid)).collect();
            writeln!(o, "domain {} done (launch {}): {}", r.host, r.prefix, names.join(", "))?;
            writeln!(o, "files in         {}", r.out.display())?;
            Ok(())
        }),
    }
}

/// The deployment summary a newcomer sees after `cargo run --release`: the processes, the
/// throughput, the hop latency, the losses, the MSE and the comparison with the in-process run.
pub fn launch(r: &LaunchReport) -> String {
    text(|o| {
        let s = &r.summary;
        let f = |v: f64| if v.is_finite() { format!("{v:.1}") } else { "-".into() };
        writeln!(
            o,
            "deployment       {} sensors, {} mode, {} steps, gains {} (launch {})",
            s.n_sensors,
            s.mode.as_str(),
            s.steps,
            s.gains_method,
            r.prefix
        )?;
        let names: Vec<String> = r.children.iter().map(|c| format!("{} [{}]", c.name, c.pid)).collect();
        writeln!(o, "processes        {}: {}", r.children.len(), names.join(", "))?;
        writeln!(o, "wall time        {:.3} s ({:.0} steps/s)", s.wall_s, s.steps_per_second)?;
        let all = &s.latency_us.all;
        writeln!(
            o,
            "hop latency      p50 {} us, p99 {} us, max {} us ({} hops)",
            f(all.p50_us),
            f(all.p99_us),
            f(all.max_us),
            all.count
        )?;
        if let Some(l) = &s.release_lateness_us {
            writeln!(
                o,
                "release lateness p50 {} us, p99 {} us, max {} us; {} ticks late",
                f(l.p50_us),
                f(l.p99_us),
                f(l.max_us),
                s.ticks_late
            )?;
        }
        writeln!(
            o,
            "lost / reordered {} / {}; recovered wake-ups {}; interrupted waits {}",
            s.lost, s.out_of_order, s.recovered_wakeups, s.interrupted_waits
        )?;
        writeln!(o, "steady-state MSE {:.6e} (final {:.6e})", s.steady_state_mse, s.final_mse)?;
        match &r.verification {
            Some(v) if v.identical => writeln!(
                o,
                "in-process run   identical, byte for byte ({})",
                v.files.iter().map(|f| f.file.as_str()).collect::<Vec<_>>().join(", ")
            )?,
            Some(v) => writeln!(
                o,
                "in-process run   DIFFERENT: {}",
                v.files.iter().filter(|f| !f.identical).map(|f| f.file.as_str()).collect::<Vec<_>>().join(", ")
            )?,
            None => writeln!(o, "in-process run   not compared (--no-verify)")?,
        }
        writeln!(o, "files in         {}", r.out.display())?;
        Ok(())
    })
}

/// The supervisor role's last line (on stderr): steps, wall time and throughput.
pub fn supervisor(s: &DeploymentSummary) -> String {
    format!("supervisor: {} steps in {:.3} s ({:.0} steps/s)\n", s.steps, s.wall_s, s.steps_per_second)
}

/// `clean`'s lines: the stale launches removed, the live ones left alone, foreign entries.
pub fn clean(s: &Sweep) -> String {
    text(|o| {
        writeln!(o, "removed {} stale launch(es){}", s.cleaned.len(), list(&s.cleaned))?;
        writeln!(o, "left {} live launch(es) alone{}", s.alive.len(), list(&s.alive))?;
        for f in &s.foreign {
            writeln!(o, "not ours, left alone: {f}")?;
        }
        Ok(())
    })
}

fn list(v: &[String]) -> String {
    if v.is_empty() {
        String::new()
    } else {
        format!(": {}", v.join(", "))
    }
}

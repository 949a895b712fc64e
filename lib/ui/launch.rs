//! What `launch`, `clean` and the supervisor role print: the deployment's summary (one domain,
//! several domains), the shared memory swept.

use std::fmt::Write;

use super::text;
use crate::deploy::cleanup::Sweep;
use crate::deploy::launch::{DomainReport, LaunchReport, Verdict};
use crate::deploy::multihost::HostsReport;
use crate::deploy::summary::DeploymentSummary;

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
            Some(v) => writeln!(o, "in-process run   DIFFERENT: {}", differing(v))?,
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
            verdict: r.verdict.clone(),
            max_late: r.max_late,
        }),
        None => text(|o| {
            let names: Vec<String> = r.children.iter().map(|c| format!("{} [{}]", c.name, c.pid)).collect();
            writeln!(o, "domain {} done (launch {}): {}", r.host, r.prefix, names.join(", "))?;
            writeln!(o, "files in         {}", r.out.display())?;
            Ok(())
        }),
    }
}

/// The processes of a launch, `name [pid]` each; a run of four or more of one kind (`sensor-node
/// 0`, `sensor-node 1`, ...) as one entry, `64 sensor-nodes [pid..pid]` (first and last pid).
pub fn process_list(children: &[crate::deploy::launch::ChildInfo]) -> String {
    let kind = |name: &str| match name.rsplit_once(' ') {
        Some((k, i)) if i.chars().all(|c| c.is_ascii_digit()) => k.to_string(),
        _ => name.to_string(),
    };
    let mut parts = Vec::new();
    let mut i = 0;
    while i < children.len() {
        let k = kind(&children[i].name);
        let run = children[i..].iter().take_while(|c| kind(&c.name) == k).count();
        if run >= 4 {
            parts.push(format!("{run} {k}s [{}..{}]", children[i].pid, children[i + run - 1].pid));
        } else {
            parts.extend(children[i..i + run].iter().map(|c| format!("{} [{}]", c.name, c.pid)));
        }
        i += run;
    }
    parts.join(", ")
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
        writeln!(o, "processes        {}: {}", r.children.len(), process_list(&r.children))?;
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
            writeln!(o, "release lateness p50 {} us, p99 {} us, max {} us", f(l.p50_us), f(l.p99_us), f(l.max_us),)?;
            writeln!(
                o,
                "late ticks       {} of {} (allowed {}: --max-late-ticks {}){}",
                s.ticks_late,
                s.steps,
                r.max_late.allowed(s.steps),
                r.max_late,
                if matches!(r.verdict, Verdict::Late { .. }) { ": TOO MANY" } else { "" }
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
            Some(v) if v.within_tolerance == Some(true) => writeln!(
                o,
                "in-process run   within {:e} (external node): max abs difference {}",
                v.tolerance.unwrap_or(0.0),
                max_differences(v)
            )?,
            Some(v) => writeln!(o, "in-process run   DIFFERENT: {}", differing(v))?,
            None => writeln!(o, "in-process run   not compared (--no-verify)")?,
        }
        for x in &s.external_nodes {
            external_score(o, x)?;
        }
        writeln!(o, "files in         {}", r.out.display())?;
        Ok(())
    })
}

/// `launch --json`: one machine-readable summary of a finished launch (on stdout).
pub fn launch_json(r: &LaunchReport) -> serde_json::Value {
    let s = &r.summary;
    let all = &s.latency_us.all;
    let code = r.verdict.exit_code();
    let num = |v: f64| if v.is_finite() { serde_json::json!(v) } else { serde_json::Value::Null };
    let mut v = serde_json::json!({
        "status": r.verdict.status(),
        "exit_code": code,
        "ended": "completed",
        "prefix": r.prefix,
        "out": r.out,
        "mode": s.mode.as_str(),
        "sensors": s.n_sensors,
        "processes": r.children.len(),
        "steps": s.steps,
        "wall_s": s.wall_s,
        "steps_per_second": s.steps_per_second,
        "hop_latency_us": { "p50": num(all.p50_us), "p99": num(all.p99_us), "max": num(all.max_us), "count": all.count },
        "release_lateness_us": s.release_lateness_us.as_ref().map(|l| serde_json::json!({
            "p50": num(l.p50_us), "p99": num(l.p99_us), "max": num(l.max_us)
        })),
        "ticks_late": s.ticks_late,
        "max_late_ticks": { "rule": r.max_late.to_string(), "allowed": r.max_late.allowed(s.steps) },
        "lost": s.lost,
        "out_of_order": s.out_of_order,
        "steady_state_mse": num(s.steady_state_mse),
        "final_mse": num(s.final_mse),
        "verification": r.verification,
    });
    if !s.external_nodes.is_empty() {
        v["external_nodes"] = serde_json::json!(s.external_nodes);
    }
    v
}

/// `launch --hosts K --json`: the verdict, every domain and the summary of the run.
pub fn hosts_json(r: &HostsReport) -> serde_json::Value {
    let code = r.verdict.exit_code();
    serde_json::json!({
        "status": r.verdict.status(), "exit_code": code, "ended": "completed", "out": r.out,
        "hosts": r.json, "summary": r.summary,
    })
}

/// `launch --json` of a launch that did not complete: why it ended and its exit code.
pub fn launch_failed_json(message: &str, exit_code: i32) -> serde_json::Value {
    let ended = if (129..=159).contains(&exit_code) { "stopped" } else { "failed" };
    serde_json::json!({ "status": format!("{ended}: {message}"), "exit_code": exit_code, "ended": ended })
}

/// `smoke`'s table: one line per check, then the verdict.
pub fn smoke(r: &crate::commands::smoke::SmokeReport) -> String {
    text(|o| {
        for c in &r.checks {
            writeln!(o, "{:<16} {:<4} {:>6.2} s  {}", c.name, c.result, c.seconds, c.detail)?;
        }
        writeln!(o, "smoke test       {} in {:.1} s", if r.ok { "passed" } else { "FAILED" }, r.seconds)?;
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

/// The score of one external sensor-node: its deviation from the reference filter, its MSE and
/// its step latency beside the Rust nodes'.
fn external_score(o: &mut String, x: &crate::deploy::summary::ExternalScore) -> std::fmt::Result {
    let f = |v: f64| if v.is_finite() { format!("{v:.1}") } else { "-".into() };
    let verdict = match (x.bit_identical, x.first_deviating_step) {
        (true, _) => "bit-identical to the reference".to_string(),
        (false, None) => {
            format!("within {:e} (first bit difference at step {})", x.tolerance, x.first_difference_step.unwrap_or(0))
        }
        (false, Some(k)) => format!("DEVIATES from step {k} (tolerance {:e})", x.tolerance),
    };
    writeln!(
        o,
        "external node {}  {} steps, max deviation {:.3e} at step {}: {verdict}",
        x.sensor, x.steps, x.max_deviation, x.max_deviation_step
    )?;
    writeln!(
        o,
        "                 MSE {:.6e} (reference filter {:.6e}, Rust nodes {:.6e})",
        x.mse, x.reference_mse, x.rust_nodes_mse
    )?;
    let (a, b) = (&x.step_latency_us, &x.rust_step_latency_us);
    writeln!(
        o,
        "                 step latency p50 {} us, p99 {} us (Rust nodes p50 {} us, p99 {} us)",
        f(a.p50_us),
        f(a.p99_us),
        f(b.p50_us),
        f(b.p99_us)
    )
}

/// The files of a numeric comparison, each with its largest difference.
fn max_differences(v: &crate::deploy::launch::Verification) -> String {
    let d = |f: &crate::deploy::launch::FileCheck| format!("{} {:.3e}", f.file, f.max_abs_difference.unwrap_or(0.0));
    v.files.iter().filter(|f| !f.identical).map(d).collect::<Vec<_>>().join(", ")
}

/// The files of a comparison that differ, each with where it first differs.
fn differing(v: &crate::deploy::launch::Verification) -> String {
    let at = |f: &crate::deploy::launch::FileCheck| match f.first_difference {
        Some(d) => format!("{} (from line {}, byte {})", f.file, d.line, d.byte),
        None => f.file.clone(),
    };
    v.files.iter().filter(|f| !f.identical).map(at).collect::<Vec<_>>().join(", ")
}

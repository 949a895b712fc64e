//! `delaytrack paper` on a short horizon draws every figure (PNG of the stated size, not blank,
//! plus SVG) and a report.md that links each one.

use std::process::Command;

fn png_info(path: &std::path::Path) -> (u32, u32, usize) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).unwrap()));
    let mut r = dec.read_info().unwrap();
    let mut buf = vec![0; r.output_buffer_size()];
    let info = r.next_frame(&mut buf).unwrap();
    let bpp = info.line_size / info.width as usize;
    let px = &buf[..info.buffer_size()];
    let bg = &px[..bpp];
    let differing = px.chunks(bpp).filter(|p| p != &bg).count();
    (info.width, info.height, differing)
}

#[test]
fn paper_draws_every_figure_and_links_it() {
    let dir = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_delaytrack"))
        .args(["paper", "--quiet", "--steps", "120", "--trials", "2", "--scan-max", "6", "--out", "p"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let p = dir.path().join("p");
    let report = std::fs::read_to_string(p.join("report.md")).unwrap();
    let figures = [
        "mse_vs_step",
        "state_errors",
        "path_3d",
        "network",
        "stability_vs_delay",
        "compare_mse",
        "links_mse_vs_drop",
        "links_mse_vs_variation",
    ];
    for name in figures {
        let png = p.join("figures").join(format!("{name}.png"));
        let (w, h, differing) = png_info(&png);
        assert_eq!((w, h), (delaytrack::io::plot::WIDTH, delaytrack::io::plot::HEIGHT), "{name}");
        assert!(differing > (w * h / 100) as usize, "{name} looks blank ({differing} pixels differ)");
        let svg = std::fs::read_to_string(p.join("figures").join(format!("{name}.svg"))).unwrap();
        assert!(svg.contains("<svg"), "{name}.svg");
        assert!(report.contains(&format!("(figures/{name}.png)")), "report.md does not link {name}");
    }
    assert!(report.contains("information limit"), "report.md names the information limit");
    // the link models: a row per drop probability 0..0.5 for hold and on-arrival, and per variation
    assert!(report.contains("## Links as they are"), "report.md has the link-model section");
    for p in ["hold", "on-arrival"] {
        for d in ["0", "0.1", "0.2", "0.3", "0.4", "0.5"] {
            assert!(report.contains(&format!("| drop | {p} | uniform | {d} |")), "report row drop {d} {p}");
        }
        for v in ["fixed", "uniform", "bursty"] {
            assert!(report.contains(&format!("| variation | {p} | {v} | 0 |")), "report row variation {v} {p}");
        }
    }
    for tb in [0, 8, 20] {
        assert!(p.join(format!("taubar_{tb:02}/mse.csv")).exists());
        assert!(report.contains(&format!("\n| {tb} |")), "report row for taubar {tb}");
    }
}

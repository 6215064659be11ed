//! Markdown tables of evaluation summaries.

use std::fmt::Write;

use super::EvalSummary;
use super::metrics::Horizons;

fn row(name: &str, h: &Horizons, stp3: bool, scale: f64) -> String {
    let v = if stp3 { h.stp3 } else { h.uniad };
    format!(
        "| {name} | {:.3} | {:.3} | {:.3} | {:.3} |",
        v[0] * scale,
        v[1] * scale,
        v[2] * scale,
        v[3] * scale
    )
}

/// The paper-style table: L2 (m) and collision rate (%) at 1 / 2 / 3 s and average, in both
/// conventions, one row per planner; then rates and latency; then the per-scenario ST-P3 L2.
pub fn markdown(summaries: &[EvalSummary]) -> String {
    let mut s = String::new();
    for (title, stp3) in [
        ("ST-P3 / VAD convention (average up to t)", true),
        ("UniAD convention (value at t)", false),
    ] {
        let _ = writeln!(s, "**L2 (m), {title}**\n");
        let _ = writeln!(
            s,
            "| planner | 1 s | 2 s | 3 s | avg |\n|---|---|---|---|---|"
        );
        for e in summaries {
            let _ = writeln!(s, "{}", row(&e.planner, &e.overall.l2, stp3, 1.0));
        }
        let _ = writeln!(s, "\n**Collision rate (%), {title}**\n");
        let _ = writeln!(
            s,
            "| planner | 1 s | 2 s | 3 s | avg |\n|---|---|---|---|---|"
        );
        for e in summaries {
            let _ = writeln!(s, "{}", row(&e.planner, &e.overall.collision, stp3, 100.0));
        }
        let _ = writeln!(s);
    }
    let _ = writeln!(
        s,
        "**Collision rate (%), heading-rotated footprint vs oriented boxes, ST-P3 averaging**\n"
    );
    let _ = writeln!(
        s,
        "| planner | 1 s | 2 s | 3 s | avg |\n|---|---|---|---|---|"
    );
    for e in summaries {
        let _ = writeln!(
            s,
            "{}",
            row(&e.planner, &e.overall.collision_oriented, true, 100.0)
        );
    }
    let _ = writeln!(
        s,
        "\n| planner | scenes | unparseable | fallback | failed | accepted backward steps | lateral manoeuvres: right / wrong side (of n) | free road: braking without cause (of n) | p50 ms | p90 ms | p99 ms | max ms |\n|---|---|---|---|---|---|---|---|---|---|---|---|"
    );
    for e in summaries {
        let _ = writeln!(
            s,
            "| {} | {} | {:.1} % | {:.1} % | {:.1} % | {} | {:.0} % / {:.0} % ({}) | {:.1} % ({}) | {:.1} | {:.1} | {:.1} | {:.1} |",
            e.planner,
            e.scenes,
            100.0 * e.unparseable_rate,
            100.0 * e.fallback_rate,
            100.0 * e.failure_rate,
            e.accepted_backward_steps,
            100.0 * e.lateral_right_side_rate,
            100.0 * e.lateral_wrong_side_rate,
            e.lateral_scenes,
            100.0 * e.free_road_short_rate,
            e.free_road_scenes,
            e.latency_ms_p50,
            e.latency_ms_p90,
            e.latency_ms_p99,
            e.latency_ms_max
        );
    }
    let scenarios: Vec<&String> = summaries
        .first()
        .map(|e| e.by_scenario.keys().collect())
        .unwrap_or_default();
    if !scenarios.is_empty() {
        let _ = writeln!(
            s,
            "\n**Per scenario: L2 avg (m, ST-P3) / collision avg (%, ST-P3)**\n"
        );
        let _ = write!(s, "| scenario | n |");
        for e in summaries {
            let _ = write!(s, " {} |", e.planner);
        }
        let _ = write!(s, "\n|---|---|");
        for _ in summaries {
            let _ = write!(s, "---|");
        }
        let _ = writeln!(s);
        for sc in scenarios {
            let n = summaries[0].by_scenario[sc].samples;
            let _ = write!(s, "| {sc} | {n} |");
            for e in summaries {
                match e.by_scenario.get(sc) {
                    Some(v) => {
                        let _ = write!(
                            s,
                            " {:.2} / {:.2} |",
                            v.l2.stp3[3],
                            100.0 * v.collision.stp3[3]
                        );
                    }
                    None => {
                        let _ = write!(s, " - |");
                    }
                }
            }
            let _ = writeln!(s);
        }
    }
    s
}

/// The ablation table: one row per input variant, ST-P3 average L2 and collision rate per
/// planner (`table[row].1[k]` is planner `names[k]`), then mirror consistency per planner.
pub fn ablation_markdown(
    names: &[String],
    table: &[(super::ablation::Ablation, Vec<EvalSummary>)],
    mirror: &[(f64, f64)],
) -> String {
    let mut s = String::new();
    let _ = writeln!(
        s,
        "**Input ablations: ST-P3 average L2 (m) / collision rate (%)**\n"
    );
    let _ = write!(s, "| input |");
    for n in names {
        let _ = write!(s, " {n} |");
    }
    let _ = write!(s, "\n|---|");
    for _ in names {
        let _ = write!(s, "---|");
    }
    let _ = writeln!(s);
    for (a, sums) in table {
        let _ = write!(s, "| {} |", a.label());
        for e in sums {
            let _ = write!(
                s,
                " {:.3} / {:.2} ({} scenes) |",
                e.overall.l2.stp3[3],
                e.overall.collision.stp3[3] * 100.0,
                e.scenes
            );
        }
        let _ = writeln!(s);
    }
    let _ = write!(s, "| mirrored: plan change, mean / max (m) |");
    for (mean, max) in mirror {
        let _ = write!(s, " {mean:.3} / {max:.2} |");
    }
    let _ = writeln!(s);
    s
}

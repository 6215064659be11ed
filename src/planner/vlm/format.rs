//! The text side of the VLM planner: the prompt from the ego status and command, and the
//! waypoint text `[(x1,y1),...,(x6,y6)]` (writing it for training targets, parsing it back).
//! Python training tools must produce byte-identical strings; `export-sft` is the reference.

use super::config::OutputFormat;
use crate::scene::{Command, NUM_WAYPOINTS, Scene, Trajectory, trajectory_from_xy};

/// Values substituted into the prompt template, formatted exactly as documented in
/// [`super::config::DEFAULT_PROMPT`].
pub fn prompt_vars(scene: &Scene) -> Vec<(&'static str, String)> {
    let s = scene.status.unwrap_or_default();
    let f1 = |v: f64| fmt_num(v, 1);
    let f2 = |v: f64| fmt_num(v, 2);
    let command = match scene.command {
        None => "none",
        Some(Command::Straight) => "go straight",
        Some(Command::Left) => "turn left",
        Some(Command::Right) => "turn right",
    };
    vec![
        ("speed", f1(s.speed())),
        ("vx", f1(s.velocity[0])),
        ("vy", f1(s.velocity[1])),
        ("accel", f1(s.acceleration[0])),
        ("yaw_rate", f2(s.yaw_rate)),
        ("command", command.to_string()),
    ]
}

/// Fills `{name}` placeholders of `template`.
pub fn render_prompt(template: &str, scene: &Scene) -> String {
    let mut out = template.to_string();
    for (k, v) in prompt_vars(scene) {
        out = out.replace(&format!("{{{k}}}"), &v);
    }
    out
}

/// Fixed-point with `decimals` digits; never "-0.00" (one spelling of zero for the grammar,
/// the parser and the Python tools).
pub fn fmt_num(v: f64, decimals: u32) -> String {
    let s = format!("{:.*}", decimals as usize, v);
    if s.trim_start_matches('-')
        .chars()
        .all(|c| c == '0' || c == '.')
    {
        s.trim_start_matches('-').to_string()
    } else {
        s
    }
}

/// `[(x1,y1),...,(x6,y6)]`, values clamped to the format's ranges.
pub fn format_waypoints(traj: &Trajectory, fmt: &OutputFormat) -> String {
    let parts: Vec<String> = traj
        .iter()
        .map(|w| {
            let x = w.x.clamp(fmt.x_range[0], fmt.x_range[1]);
            let y = w.y.clamp(fmt.y_range[0], fmt.y_range[1]);
            format!(
                "({},{})",
                fmt_num(x, fmt.decimals),
                fmt_num(y, fmt.decimals)
            )
        })
        .collect();
    format!("[{}]", parts.join(","))
}

/// Why a generated text is not a trajectory.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ParseError {
    #[error("unparseable: {0}")]
    Syntax(String),
    #[error("unparseable: expected 6 waypoints, found {0}")]
    Count(usize),
}

/// Parses `[(x1,y1),...,(x6,y6)]` (whitespace tolerated). Exactly six pairs of finite numbers,
/// nothing else; outputs are never padded or truncated.
pub fn parse_waypoints(text: &str) -> Result<Trajectory, ParseError> {
    let t: String = text.chars().filter(|c| !c.is_whitespace()).collect();
    let inner = t
        .strip_prefix('[')
        .and_then(|s| s.strip_suffix(']'))
        .ok_or_else(|| ParseError::Syntax(format!("not a bracketed list: {text:?}")))?;
    let inner = inner
        .strip_prefix('(')
        .and_then(|s| s.strip_suffix(')'))
        .ok_or_else(|| ParseError::Syntax(format!("no parenthesised pairs: {text:?}")))?;
    let pairs: Vec<&str> = inner.split("),(").collect();
    if pairs.len() != NUM_WAYPOINTS {
        return Err(ParseError::Count(pairs.len()));
    }
    let mut xy = [[0.0; 2]; NUM_WAYPOINTS];
    for (i, p) in pairs.iter().enumerate() {
        let (a, b) = p
            .split_once(',')
            .ok_or_else(|| ParseError::Syntax(format!("pair {} is not x,y: {p:?}", i + 1)))?;
        for (j, v) in [a, b].into_iter().enumerate() {
            let n: f64 = v.parse().map_err(|_| {
                ParseError::Syntax(format!("pair {}: {v:?} is not a number", i + 1))
            })?;
            if !n.is_finite() {
                return Err(ParseError::Syntax(format!("pair {}: non-finite", i + 1)));
            }
            xy[i][j] = n;
        }
    }
    Ok(trajectory_from_xy(xy))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::scene::{BevGrid, EgoStatus, Extent, GridFrame};

    #[test]
    fn format_and_parse_round_trip() {
        let t = trajectory_from_xy([
            [1.234, -0.001],
            [2.5, 0.0],
            [3.75, 0.1],
            [5.0, 0.25],
            [6.25, -1.5],
            [7.5, 2.0],
        ]);
        let s = format_waypoints(&t, &OutputFormat::default());
        assert_eq!(
            s,
            "[(1.23,0.00),(2.50,0.00),(3.75,0.10),(5.00,0.25),(6.25,-1.50),(7.50,2.00)]"
        );
        let p = parse_waypoints(&s).unwrap();
        assert!((p[5].y - 2.0).abs() < 1e-12 && (p[0].x - 1.23).abs() < 1e-12);
        assert_eq!(p[5].t, 3.0);
    }

    #[test]
    fn malformed_outputs_are_errors_not_padding() {
        assert!(matches!(
            parse_waypoints("[(1.00,0.00),(2.00,0.00)]"),
            Err(ParseError::Count(2))
        ));
        assert!(parse_waypoints("(1,2)").is_err());
        assert!(parse_waypoints("[(1.00,0.00),(2.00,x),(1,1),(1,1),(1,1),(1,1)]").is_err());
        assert!(parse_waypoints("").is_err());
    }

    #[test]
    fn prompt_placeholders() {
        let scene = Scene {
            bev: BevGrid {
                rows: 1,
                cols: 1,
                channels: 1,
                data: vec![0.0],
                frame: GridFrame::forward_up(Extent::default()),
            }
            .into(),
            map: vec![],
            pose: None,
            status: Some(EgoStatus {
                velocity: [3.0, 4.0],
                acceleration: [-0.04, 0.0],
                yaw_rate: -0.001,
            }),
            command: Some(Command::Left),
            timestamp_us: 0,
        };
        assert_eq!(
            render_prompt("v={speed} a={accel} w={yaw_rate} c={command}", &scene),
            "v=5.0 a=0.0 w=0.00 c=turn left"
        );
    }
}

//! The identification's data from a flight log: each axis's stretches of flight under the
//! daemon's velocity setpoints (hovering or tracking), the setpoint sent and the velocity
//! measured at every step.

use super::identify::Segment;

/// The axis groups identified: horizontal (north and east pooled) and vertical.
pub const GROUPS: [(&str, &[usize]); 2] = [("horizontal", &[0, 1]), ("vertical", &[2])];

/// A gap between steps longer than this ends a segment, s.
const MAX_GAP_S: f64 = 0.2;

/// Segments of each NED axis from a flight log's CSV text (`flightlog::HEADER`): rows in
/// `hovering` or `tracking` with both a setpoint and a measured velocity.
pub fn axis_segments(csv: &str) -> Result<[Vec<Segment>; 3], String> {
    let mut lines = csv.lines();
    if lines.next() != Some(crate::flightlog::HEADER) {
        return Err("not a fieldpilot flight log (header differs)".into());
    }
    let mut out: [Vec<Segment>; 3] = Default::default();
    let mut open = false;
    let mut last_t = f64::NEG_INFINITY;
    for line in lines {
        let c: Vec<&str> = line.split(',').collect();
        if c.len() != 18 {
            break; // a torn last line
        }
        let f = |i: usize| c[i].parse::<f64>().ok().filter(|x| x.is_finite());
        let Some(t) = f(0) else { break };
        let flying = matches!(c[1], "hovering" | "tracking");
        let row: Option<[(f64, f64); 3]> =
            (|| Some([(f(12)?, f(5)?), (f(13)?, f(6)?), (f(14)?, f(7)?)]))();
        match (flying, row) {
            (true, Some(r)) => {
                if !open || t - last_t > MAX_GAP_S {
                    for axis in out.iter_mut() {
                        axis.push(Vec::new());
                    }
                    open = true;
                }
                for (a, (u, y)) in r.into_iter().enumerate() {
                    if let Some(s) = out[a].last_mut() {
                        s.push((t, u, y));
                    }
                }
                last_t = t;
            }
            _ => open = false,
        }
    }
    for axis in out.iter_mut() {
        axis.retain(|s| s.len() >= 3);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_steps_under_setpoints_are_taken_and_gaps_split_them() {
        let row = |t: f64, mode: &str, sp: &str| {
            format!("{t},{mode},0,0,-1,0.1,0.2,0.3,0,0,0,-1,{sp},,,1")
        };
        let mut csv = format!("{}\n", crate::flightlog::HEADER);
        for k in 0..10 {
            csv += &row(k as f64 * 0.01, "taking_off", ",,");
            csv += "\n";
        }
        for k in 10..20 {
            csv += &row(k as f64 * 0.01, "hovering", "0.5,0.6,0.7");
            csv += "\n";
        }
        for k in 50..60 {
            csv += &row(k as f64 * 0.01, "tracking", "0.5,0.6,0.7");
            csv += "\n";
        }
        let s = axis_segments(&csv).unwrap();
        assert_eq!(s[0].len(), 2, "{s:?}");
        assert_eq!(s[0][0].len(), 10);
        assert_eq!(s[1][1][0], (0.5, 0.6, 0.2));
        assert_eq!(s[2][0][0], (0.1, 0.7, 0.3));
        assert!(axis_segments("a,b\n").is_err());
    }
}

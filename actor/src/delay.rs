//! SUMO's tripinfo output read back, and RESCO's delay metric over it.
//!
//! RESCO (Ault & Sharon 2021) measures a controller by the mean delay per vehicle: for each trip
//! SUMO wrote (`--tripinfo-output.write-unfinished`, so vehicles still on their way at the end
//! count with what they lost so far), `timeLoss + departDelay`; for each vehicle of the route
//! files that departs inside the window but was never inserted, `end − scheduled depart`; the
//! sum divided by all of them. A controller that blocks the entries cannot hide its queue
//! outside the network that way.

use std::path::{Path, PathBuf};

#[derive(Debug, thiserror::Error)]
#[error("{path}: {message}")]
pub struct TripinfoError {
    pub path: PathBuf,
    pub message: String,
}

/// One `<tripinfo>` element.
#[derive(Debug, Clone, PartialEq)]
pub struct Trip {
    pub id: String,
    /// Simulated second it entered the network (−1 when SUMO never inserted it).
    pub depart_s: f64,
    /// Seconds between its scheduled and its actual departure.
    pub depart_delay_s: f64,
    /// Insertion to arrival, or to the end when it had not arrived.
    pub duration_s: f64,
    /// Seconds it stood (speed below 0.1 m/s).
    pub waiting_time_s: f64,
    /// Seconds lost against driving at its desired speed.
    pub time_loss_s: f64,
    /// Whether it reached its destination (SUMO writes `arrival="-1"` otherwise).
    pub arrived: bool,
}

/// Reads SUMO's tripinfo output.
pub fn read_tripinfo(path: &Path) -> Result<Vec<Trip>, TripinfoError> {
    let bad = |message: String| TripinfoError { path: path.to_owned(), message };
    let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
    let lines = crate::netfile::Lines::new(&text);
    let mut reader = quick_xml::Reader::from_str(&text);
    let mut trips = Vec::new();
    loop {
        let line = lines.line(reader.buffer_position());
        match reader.read_event().map_err(|e| bad(format!("line {line}: {e}")))? {
            quick_xml::events::Event::Start(e) | quick_xml::events::Event::Empty(e)
                if e.name().as_ref().as_bytes() == b"tripinfo" =>
            {
                let attrs = crate::network::Attrs::read(&e).map_err(|m| bad(format!("line {line}: {m}")))?;
                let get = |name: &str| attrs.number(name).map_err(|m| bad(format!("line {line}: {m}")));
                trips.push(Trip {
                    id: attrs.need("id").map_err(|m| bad(format!("line {line}: {m}")))?.to_owned(),
                    depart_s: get("depart")?,
                    depart_delay_s: get("departDelay")?,
                    duration_s: get("duration")?,
                    waiting_time_s: get("waitingTime")?,
                    time_loss_s: get("timeLoss")?,
                    arrived: get("arrival")? >= 0.0,
                });
            }
            quick_xml::events::Event::Eof => break,
            _ => {}
        }
    }
    Ok(trips)
}

/// One run's figures under RESCO's metric.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DelaySummary {
    /// RESCO's mean delay per vehicle, s.
    pub delay_s: f64,
    /// Vehicles counted: trips SUMO wrote plus vehicles never inserted.
    pub vehicles: usize,
    /// Trips that arrived within the window (throughput).
    pub trips: usize,
    /// Inserted, still on their way at the end.
    pub unfinished: usize,
    /// Scheduled inside the window, never inserted.
    pub never_inserted: usize,
    /// Means over the trips SUMO wrote, s.
    pub trip_time_s: f64,
    pub waiting_time_s: f64,
}

/// RESCO's delay over `trips` (the window's tripinfo), with `scheduled` the route files' vehicles
/// departing in the window (id, depart) and `end_s` the window's end.
pub fn resco_delay(trips: &[Trip], scheduled: &[(String, f64)], end_s: f64) -> DelaySummary {
    let written: rustc_hash::FxHashSet<&str> =
        trips.iter().filter(|t| t.depart_s >= 0.0).map(|t| t.id.as_str()).collect();
    let inserted: Vec<&Trip> = trips.iter().filter(|t| t.depart_s >= 0.0).collect();
    let mut total: f64 = inserted.iter().map(|t| t.time_loss_s + t.depart_delay_s).sum();
    let mut never_inserted = 0;
    for (id, depart) in scheduled {
        if !written.contains(id.as_str()) {
            total += (end_s - depart).max(0.0);
            never_inserted += 1;
        }
    }
    let vehicles = inserted.len() + never_inserted;
    let mean = |f: fn(&Trip) -> f64| {
        if inserted.is_empty() { 0.0 } else { inserted.iter().map(|t| f(t)).sum::<f64>() / inserted.len() as f64 }
    };
    DelaySummary {
        delay_s: if vehicles == 0 { 0.0 } else { total / vehicles as f64 },
        vehicles,
        trips: inserted.iter().filter(|t| t.arrived).count(),
        unfinished: inserted.iter().filter(|t| !t.arrived).count(),
        never_inserted,
        trip_time_s: mean(|t| t.duration_s),
        waiting_time_s: mean(|t| t.waiting_time_s),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn trip(id: &str, depart: f64, delay: f64, loss: f64, arrived: bool) -> Trip {
        Trip {
            id: id.into(),
            depart_s: depart,
            depart_delay_s: delay,
            duration_s: 100.0,
            waiting_time_s: 10.0,
            time_loss_s: loss,
            arrived,
        }
    }

    #[test]
    fn delay_counts_trips_unfinished_and_never_inserted_vehicles() {
        let trips = vec![
            trip("a", 10.0, 2.0, 20.0, true),
            trip("b", 20.0, 0.0, 40.0, false),
            // Written by write-unfinished while still waiting to enter: counted as never inserted.
            trip("c", -1.0, 0.0, 0.0, false),
        ];
        let scheduled = vec![("a".into(), 8.0), ("b".into(), 20.0), ("c".into(), 3000.0), ("d".into(), 3500.0)];
        let s = resco_delay(&trips, &scheduled, 3600.0);
        assert_eq!((s.vehicles, s.trips, s.unfinished, s.never_inserted), (4, 1, 1, 2));
        // (22 + 40 + 600 + 100) / 4.
        assert!((s.delay_s - 190.5).abs() < 1e-9, "{}", s.delay_s);
        assert!((s.trip_time_s - 100.0).abs() < 1e-9);
    }

    #[test]
    fn tripinfo_is_read_with_ids_and_depart_delays() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("t.xml");
        std::fs::write(
            &path,
            r#"<tripinfos>
    <tripinfo id="v0" depart="10.00" departLane="a_0" departDelay="1.50" arrival="70.00" duration="60.00" routeLength="500" waitingTime="5.00" timeLoss="12.25"/>
    <tripinfo id="v1" depart="20.00" departDelay="0.00" arrival="-1" duration="80.00" waitingTime="30.00" timeLoss="41.00"/>
</tripinfos>"#,
        )
        .unwrap();
        let trips = read_tripinfo(&path).unwrap();
        assert_eq!(trips.len(), 2);
        assert_eq!(trips[0].id, "v0");
        assert_eq!((trips[0].depart_delay_s, trips[0].time_loss_s, trips[0].arrived), (1.5, 12.25, true));
        assert!(!trips[1].arrived);
        std::fs::write(&path, "<tripinfos>\n<tripinfo id=\"x\" depart=\"oops\"/>\n</tripinfos>").unwrap();
        let e = read_tripinfo(&path).unwrap_err().to_string();
        assert!(e.contains("t.xml: line 2") && e.contains("depart"), "{e}");
    }
}

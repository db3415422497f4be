//! Fuzzing the TraCI step-reply decoder with proptest: valid replies decode exactly; truncated,
//! corrupted and arbitrary replies are errors or values, never panics. Each property runs
//! PROPTEST_CASES inputs (3000 by default; `make fuzz` runs 100 000 each).

use actor::sim::VehicleSink;
use actor::traci::commands::{Expect, cmd, decode_step_reply, var};
use actor::traci::storage::{Writer, ty};
use proptest::prelude::*;

#[derive(Default)]
struct Collect(Vec<(String, String, f64, f64)>, Vec<String>);

impl VehicleSink for Collect {
    fn vehicle(&mut self, id: &str, lane: &str, position: f64, speed: f64) {
        self.0.push((id.to_owned(), lane.to_owned(), position, speed));
    }

    fn arrived(&mut self, id: &str) {
        self.1.push(id.to_owned());
    }
}

#[derive(Debug, Clone)]
struct Reply {
    queued: Vec<bool>, // true: a subscription (status + first result), false: a set command
    vehicles: Vec<(String, String, f64, f64)>,
    arrived: Vec<String>,
    counts: [i32; 3],
    time: f64,
}

fn status(w: &mut Writer, command: u8) {
    let mut p = Writer::default();
    p.u8(0).string("");
    w.command(command, &p.buf);
}

fn vehicle_block(w: &mut Writer, id: &str, lane: &str, pos: f64, speed: f64) {
    let mut p = Writer::default();
    p.string(id).u8(3);
    p.u8(var::VEHICLE_LANE_ID).u8(0).typed_string(lane);
    p.u8(var::VEHICLE_LANE_POSITION).u8(0).u8(ty::DOUBLE).f64(pos);
    p.u8(var::VEHICLE_SPEED).u8(0).u8(ty::DOUBLE).f64(speed);
    w.command(cmd::RESPONSE_SUBSCRIBE_VEHICLE, &p.buf);
}

fn encode(reply: &Reply) -> (Vec<u8>, Vec<Expect>) {
    let mut w = Writer::default();
    let mut expect = Vec::new();
    for &sub in &reply.queued {
        if sub {
            status(&mut w, cmd::SUBSCRIBE_VEHICLE);
            vehicle_block(&mut w, "v0", "", -1_073_741_824.0, -1_073_741_824.0);
            expect.push(Expect::Subscription(cmd::RESPONSE_SUBSCRIBE_VEHICLE));
        } else {
            status(&mut w, cmd::SET_TL);
            expect.push(Expect::Status(cmd::SET_TL));
        }
    }
    status(&mut w, cmd::SIMULATION_STEP);
    w.i32(reply.vehicles.len() as i32 + 1);
    let mut sim = Writer::default();
    sim.string("").u8(5);
    sim.u8(var::SIM_TIME).u8(0).u8(ty::DOUBLE).f64(reply.time);
    let ints = [var::SIM_DEPARTED_NUMBER, var::SIM_STARTING_TELEPORT_NUMBER, var::SIM_MIN_EXPECTED_NUMBER];
    for (v, value) in ints.into_iter().zip(reply.counts) {
        sim.u8(v).u8(0).typed_i32(value);
    }
    let arrived: Vec<&str> = reply.arrived.iter().map(String::as_str).collect();
    sim.u8(var::SIM_ARRIVED_IDS).u8(0).typed_string_list(&arrived);
    w.command(cmd::RESPONSE_SUBSCRIBE_SIMULATION, &sim.buf);
    for (id, lane, pos, speed) in &reply.vehicles {
        vehicle_block(&mut w, id, lane, *pos, *speed);
    }
    (w.buf, expect)
}

fn reply() -> impl Strategy<Value = Reply> {
    let vehicle = (
        "v[0-9]{1,6}",
        prop_oneof!["", "[A-Z][0-9]_[0-9]-J[0-9]_[0-9]_[0-3]", ":J[0-9]_[0-9]_[0-9]{1,2}_0", ".{0,300}"],
        -1e3f64..1e3,
        0f64..40.0,
    );
    (
        proptest::collection::vec(any::<bool>(), 0..6),
        proptest::collection::vec(vehicle, 0..40),
        proptest::collection::vec("v[0-9]{1,6}", 0..5),
        [0i32..100, 0..10, 0..1000],
        0f64..1e5,
    )
        .prop_map(|(queued, vehicles, arrived, counts, time)| Reply { queued, vehicles, arrived, counts, time })
}

fn cases() -> u32 {
    std::env::var("PROPTEST_CASES").ok().and_then(|v| v.parse().ok()).unwrap_or(3000)
}

proptest! {
    #![proptest_config(ProptestConfig { cases: cases(), ..ProptestConfig::default() })]

    #[test]
    fn valid_replies_decode_exactly(r in reply()) {
        let (bytes, expect) = encode(&r);
        let mut sink = Collect::default();
        let counts = decode_step_reply(&bytes, &expect, &mut sink).unwrap();
        prop_assert_eq!(sink.0, r.vehicles.clone());
        prop_assert_eq!(&sink.1, &r.arrived);
        prop_assert_eq!(counts.arrived as usize, r.arrived.len());
        prop_assert_eq!([counts.departed as i32, counts.teleports as i32, counts.min_expected as i32], r.counts);
        prop_assert_eq!(counts.time, r.time);
    }

    #[test]
    fn every_truncation_is_an_error(r in reply(), cut in any::<prop::sample::Index>()) {
        let (bytes, expect) = encode(&r);
        let at = cut.index(bytes.len());
        prop_assert!(decode_step_reply(&bytes[..at], &expect, &mut Collect::default()).is_err());
    }

    #[test]
    fn corrupted_replies_never_panic(r in reply(), flips in proptest::collection::vec((any::<prop::sample::Index>(), any::<u8>()), 1..8)) {
        let (mut bytes, expect) = encode(&r);
        for (at, value) in flips {
            let i = at.index(bytes.len());
            bytes[i] = value;
        }
        let _ = decode_step_reply(&bytes, &expect, &mut Collect::default());
    }

    #[test]
    fn arbitrary_bytes_never_panic(bytes in proptest::collection::vec(any::<u8>(), 0..512), subs in proptest::collection::vec(any::<bool>(), 0..3)) {
        let expect: Vec<Expect> = subs.iter().map(|&s| if s { Expect::Subscription(cmd::RESPONSE_SUBSCRIBE_VEHICLE) } else { Expect::Status(cmd::SET_TL) }).collect();
        let _ = decode_step_reply(&bytes, &expect, &mut Collect::default());
    }
}

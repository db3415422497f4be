//! Typed TraCI commands over a [`Connection`], with replies decoded into values.
//!
//! Commands that only change SUMO (signal states, routes, vehicles, subscriptions) are queued
//! and sent in the same message as the next `simulationStep`, so that one simulated second costs
//! one round trip. Their status blocks come back in order and are checked one by one.

use super::TraciError;
use super::connection::Connection;
use super::storage::{DecodeError, Reader, Writer, ty};

/// The TraCI API version this client speaks (SUMO 1.28 reports 22).
pub const API_VERSION: i32 = 22;

/// Command ids.
pub mod cmd {
    pub const GET_VERSION: u8 = 0x00;
    pub const SIMULATION_STEP: u8 = 0x02;
    pub const CLOSE: u8 = 0x7F;
    pub const GET_TL: u8 = 0xa2;
    pub const SET_TL: u8 = 0xc2;
    pub const SET_VEHICLE: u8 = 0xc4;
    pub const SET_ROUTE: u8 = 0xc6;
    pub const SET_POI: u8 = 0xc7;
    pub const SET_GUI: u8 = 0xcc;
    pub const GET_JUNCTION: u8 = 0xa9;
    pub const RESPONSE_GET_JUNCTION: u8 = 0xb9;
    pub const SUBSCRIBE_VEHICLE: u8 = 0xd4;
    pub const SUBSCRIBE_SIMULATION: u8 = 0xdb;
    pub const RESPONSE_GET_TL: u8 = 0xb2;
    pub const RESPONSE_SUBSCRIBE_VEHICLE: u8 = 0xe4;
    pub const RESPONSE_SUBSCRIBE_SIMULATION: u8 = 0xeb;
}

/// Variable ids, by domain.
pub mod var {
    pub const TL_RED_YELLOW_GREEN_STATE: u8 = 0x20;
    pub const ROUTE_ADD: u8 = 0x80;
    pub const VEHICLE_ADD_FULL: u8 = 0x85;
    pub const VEHICLE_SPEED: u8 = 0x40;
    pub const VEHICLE_LANE_ID: u8 = 0x51;
    pub const VEHICLE_LANE_POSITION: u8 = 0x56;
    pub const SIM_TIME: u8 = 0x66;
    pub const SIM_DEPARTED_NUMBER: u8 = 0x73;
    pub const SIM_DEPARTED_IDS: u8 = 0x74;
    pub const SIM_STARTING_TELEPORT_NUMBER: u8 = 0x75;
    pub const SIM_ARRIVED_IDS: u8 = 0x7a;
    pub const SIM_MIN_EXPECTED_NUMBER: u8 = 0x7d;
    pub const SIM_COLLIDING_VEHICLES_NUMBER: u8 = 0x80;
    pub const POSITION: u8 = 0x42;
    pub const POI_TYPE: u8 = 0x4f;
    pub const POI_ADD: u8 = 0x80;
    pub const GUI_SCREENSHOT: u8 = 0xa5;
}

/// TraCI's "no value" double, sent for a vehicle that is subscribed but not yet inserted.
pub const INVALID_DOUBLE: f64 = -1_073_741_824.0;

pub use crate::sim::{SimulationCounts, VehicleSink};

/// What a queued command expects back besides its status block.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Expect {
    /// A set command: its status block only.
    Status(u8),
    /// A subscription (the response id given): a status block followed by the subscription's first result block.
    Subscription(u8),
}

pub struct Client {
    connection: Connection,
    queue: Writer,
    expected: Vec<Expect>,
    scratch: Writer,
}

impl Client {
    pub fn new(connection: Connection) -> Self {
        Self { connection, queue: Writer::default(), expected: Vec::new(), scratch: Writer::default() }
    }

    /// Checks the server's API version.
    pub fn handshake(&mut self) -> Result<String, TraciError> {
        let mut w = Writer::default();
        w.command(cmd::GET_VERSION, &[]);
        let reply = self.connection.exchange(&w.buf)?;
        let mut r = Reader::new(reply);
        read_status(&mut r, cmd::GET_VERSION)?;
        let mut block = read_block(&mut r, cmd::GET_VERSION)?;
        let api = block.i32()?;
        let name = block.string()?.to_owned();
        if api != API_VERSION {
            return Err(TraciError::Version { expected: API_VERSION, got: api, name });
        }
        Ok(name)
    }

    fn queue(&mut self, id: u8, expect: Expect) {
        self.queue.command(id, &self.scratch.buf);
        self.scratch.buf.clear();
        self.expected.push(expect);
    }

    /// Queues a new red/yellow/green state for traffic light `tls` (one character per link).
    pub fn queue_signal_state(&mut self, tls: &str, state: &str) {
        self.scratch.u8(var::TL_RED_YELLOW_GREEN_STATE).string(tls).typed_string(state);
        self.queue(cmd::SET_TL, Expect::Status(cmd::SET_TL));
    }

    /// Queues a route made of `edges`.
    pub fn queue_add_route(&mut self, id: &str, edges: &[&str]) {
        self.scratch.u8(var::ROUTE_ADD).string(id).typed_string_list(edges);
        self.queue(cmd::SET_ROUTE, Expect::Status(cmd::SET_ROUTE));
    }

    /// Queues a vehicle that departs now on `route`, then subscribes to its lane, lane position
    /// and speed, so that it reports every step from its insertion until it leaves.
    pub fn queue_add_vehicle(&mut self, id: &str, route: &str, depart_lane: &str, depart_speed: &str) {
        self.queue_add_departure(&crate::sim::Departure {
            id,
            route,
            type_id: "DEFAULT_VEHTYPE",
            depart_lane,
            depart_pos: "base",
            depart_speed,
        });
        self.queue_subscribe_vehicle(id);
    }

    /// Queues a vehicle that departs now with its type and departure attributes (ADD_FULL, the
    /// arrival and person fields at SUMO's defaults); no subscription (a route file's vehicle
    /// is followed as the route files' vehicles are).
    pub fn queue_add_departure(&mut self, d: &crate::sim::Departure<'_>) {
        let strings = [
            d.route,
            d.type_id,
            "now",
            d.depart_lane,
            d.depart_pos,
            d.depart_speed,
            "current",
            "max",
            "current",
            "",
            "",
            "",
        ];
        self.scratch.u8(var::VEHICLE_ADD_FULL).string(d.id).u8(ty::COMPOUND).i32(14);
        for s in strings {
            self.scratch.typed_string(s);
        }
        self.scratch.typed_i32(0).typed_i32(0);
        self.queue(cmd::SET_VEHICLE, Expect::Status(cmd::SET_VEHICLE));
    }

    /// Queues a subscription to vehicle `id`'s lane, lane position and speed (a vehicle SUMO
    /// inserted from a route file, say), reported with every step from the next one on.
    pub fn queue_subscribe_vehicle(&mut self, id: &str) {
        self.scratch.f64(INVALID_DOUBLE).f64(INVALID_DOUBLE).string(id).u8(3);
        self.scratch.u8(var::VEHICLE_LANE_ID).u8(var::VEHICLE_LANE_POSITION).u8(var::VEHICLE_SPEED);
        self.queue(cmd::SUBSCRIBE_VEHICLE, Expect::Subscription(cmd::RESPONSE_SUBSCRIBE_VEHICLE));
    }

    /// Subscribes to the simulation counters reported in [`SimulationCounts`] (sent at once;
    /// `pending` is counted by the backend, not read from SUMO).
    pub fn subscribe_simulation(&mut self) -> Result<(), TraciError> {
        self.subscribe_simulation_variables(false)
    }

    /// [`Client::subscribe_simulation`] with the ids of the vehicles that departed in each step
    /// as well ([`VehicleSink::departed`]): what a scenario whose route files insert vehicles
    /// needs to subscribe to them. Replaces the simulation subscription.
    pub fn subscribe_departures(&mut self) -> Result<(), TraciError> {
        self.subscribe_simulation_variables(true)
    }

    fn subscribe_simulation_variables(&mut self, departed_ids: bool) -> Result<(), TraciError> {
        let mut variables = vec![
            var::SIM_TIME,
            var::SIM_DEPARTED_NUMBER,
            var::SIM_ARRIVED_IDS,
            var::SIM_STARTING_TELEPORT_NUMBER,
            var::SIM_MIN_EXPECTED_NUMBER,
            var::SIM_COLLIDING_VEHICLES_NUMBER,
        ];
        if departed_ids {
            variables.push(var::SIM_DEPARTED_IDS);
        }
        self.scratch.f64(0.0).f64(2_147_483_647.0).string("").u8(variables.len() as u8);
        for v in variables {
            self.scratch.u8(v);
        }
        self.queue(cmd::SUBSCRIBE_SIMULATION, Expect::Subscription(cmd::RESPONSE_SUBSCRIBE_SIMULATION));
        self.flush()
    }

    /// Sends the queued commands on their own and checks their replies.
    pub fn flush(&mut self) -> Result<(), TraciError> {
        if self.expected.is_empty() {
            return Ok(());
        }
        let expected = std::mem::take(&mut self.expected);
        let reply = self.connection.exchange(&self.queue.buf);
        self.queue.buf.clear();
        let mut r = Reader::new(reply?);
        read_queued(&mut r, &expected)?;
        ensure_consumed(&r)
    }

    /// Sends the queued commands and one `simulationStep`; feeds every subscribed vehicle to `sink`.
    pub fn step(&mut self, sink: &mut dyn VehicleSink) -> Result<SimulationCounts, TraciError> {
        self.queue.command(cmd::SIMULATION_STEP, &0.0f64.to_be_bytes());
        let expected = std::mem::take(&mut self.expected);
        let reply = self.connection.exchange(&self.queue.buf);
        self.queue.buf.clear();
        decode_step_reply(reply?, &expected, sink)
    }

    /// Sends one GET of `variable` of object `id` on its own (after the queued commands) and
    /// returns the reply's value, past its variable and id (one round trip).
    fn get(&mut self, command: u8, response: u8, variable: u8, id: &str) -> Result<Reader<'_>, TraciError> {
        self.flush()?;
        let mut w = Writer::default();
        let mut payload = Writer::default();
        payload.u8(variable).string(id);
        w.command(command, &payload.buf);
        let reply = self.connection.exchange(&w.buf)?;
        let mut r = Reader::new(reply);
        read_status(&mut r, command)?;
        let mut block = read_block(&mut r, response)?;
        let _var = block.u8()?;
        let _id = block.string()?;
        Ok(block)
    }

    /// Reads a traffic light's current state string (one round trip).
    pub fn signal_state(&mut self, tls: &str) -> Result<String, TraciError> {
        let mut value = self.get(cmd::GET_TL, cmd::RESPONSE_GET_TL, var::TL_RED_YELLOW_GREEN_STATE, tls)?;
        Ok(value.typed_string()?.to_owned())
    }

    /// A junction's position in network coordinates, metres (one round trip).
    pub fn junction_position(&mut self, junction: &str) -> Result<(f64, f64), TraciError> {
        let mut value = self.get(cmd::GET_JUNCTION, cmd::RESPONSE_GET_JUNCTION, var::POSITION, junction)?;
        let at = value.position();
        let found = value.u8()?;
        if found != ty::POSITION_2D {
            return Err(DecodeError::WrongType { at, expected: ty::POSITION_2D, found }.into());
        }
        Ok((value.f64()?, value.f64()?))
    }

    /// Queues a point of interest `id` at (`x`, `y`) whose type is `kind` (sumo-gui can draw a
    /// POI's type as text beside it), coloured `rgba`, on `layer`.
    pub fn queue_poi_add(&mut self, id: &str, (x, y): (f64, f64), rgba: [u8; 4], kind: &str, layer: i32) {
        self.scratch.u8(var::POI_ADD).string(id).u8(ty::COMPOUND).i32(9);
        self.scratch.typed_string(kind).u8(ty::COLOR);
        for c in rgba {
            self.scratch.u8(c);
        }
        self.scratch.typed_i32(layer).u8(ty::POSITION_2D).f64(x).f64(y).typed_string("");
        for size in [1.0, 1.0, 0.0] {
            self.scratch.u8(ty::DOUBLE).f64(size);
        }
        self.scratch.typed_string("");
        self.queue(cmd::SET_POI, Expect::Status(cmd::SET_POI));
    }

    /// Queues a new type (the text sumo-gui shows) for the point of interest `id`.
    pub fn queue_poi_type(&mut self, id: &str, kind: &str) {
        self.scratch.u8(var::POI_TYPE).string(id).typed_string(kind);
        self.queue(cmd::SET_POI, Expect::Status(cmd::SET_POI));
    }

    /// Queues a screenshot of sumo-gui's view `view` into `file` (the format from its
    /// extension), taken when the next step has been drawn; `width`, `height` −1: the view's.
    pub fn queue_screenshot(&mut self, view: &str, file: &str, width: i32, height: i32) {
        self.scratch.u8(var::GUI_SCREENSHOT).string(view).u8(ty::COMPOUND).i32(3);
        self.scratch.typed_string(file).typed_i32(width).typed_i32(height);
        self.queue(cmd::SET_GUI, Expect::Status(cmd::SET_GUI));
    }

    /// Asks SUMO to end the simulation and exit.
    pub fn close(&mut self) -> Result<(), TraciError> {
        let mut w = Writer::default();
        w.command(cmd::CLOSE, &[]);
        let reply = self.connection.exchange(&w.buf)?;
        read_status(&mut Reader::new(reply), cmd::CLOSE)
    }
}

/// Decodes a full `simulationStep` reply: the queued commands' replies, then the step's own
/// status, then every subscription result. Public so that it can be fuzzed on its own.
pub fn decode_step_reply(
    reply: &[u8],
    queued: &[Expect],
    sink: &mut dyn VehicleSink,
) -> Result<SimulationCounts, TraciError> {
    let mut r = Reader::new(reply);
    read_queued(&mut r, queued)?;
    read_status(&mut r, cmd::SIMULATION_STEP)?;
    let count = r.count(2)?;
    let mut counts = SimulationCounts::default();
    for _ in 0..count {
        read_subscription_block(&mut r, sink, &mut counts)?;
    }
    ensure_consumed(&r)?;
    Ok(counts)
}

fn read_queued(r: &mut Reader<'_>, queued: &[Expect]) -> Result<(), TraciError> {
    for &expect in queued {
        match expect {
            Expect::Status(command) => read_status(r, command)?,
            Expect::Subscription(response) => {
                let subscribe = response.wrapping_sub(0x10);
                read_status(r, subscribe)?;
                let len = r.command_length()?;
                let mut block = r.sub(len)?;
                let at = r.position();
                let found = block.u8()?;
                if found != response {
                    return Err(DecodeError::WrongCommand { at, expected: response, found }.into());
                }
            }
        }
    }
    Ok(())
}

fn ensure_consumed(r: &Reader<'_>) -> Result<(), TraciError> {
    if r.is_empty() {
        Ok(())
    } else {
        Err(DecodeError::BadLength { at: r.position(), value: r.remaining() as i64 }.into())
    }
}

/// A status block: `len | command | result | description`.
fn read_status(r: &mut Reader<'_>, command: u8) -> Result<(), TraciError> {
    let len = r.command_length()?;
    let at = r.position();
    let mut block = r.sub(len)?;
    let found = block.u8()?;
    if found != command {
        return Err(DecodeError::WrongCommand { at, expected: command, found }.into());
    }
    let result = block.u8()?;
    let message = block.string()?;
    if result != 0 {
        return Err(TraciError::Rejected { command, message: message.to_owned() });
    }
    Ok(())
}

/// A response block with a known id; returns a reader over what follows the id.
fn read_block<'a>(r: &mut Reader<'a>, id: u8) -> Result<Reader<'a>, TraciError> {
    let len = r.command_length()?;
    let at = r.position();
    let mut block = r.sub(len)?;
    let found = block.u8()?;
    if found != id {
        return Err(DecodeError::WrongCommand { at, expected: id, found }.into());
    }
    Ok(block)
}

fn read_subscription_block(
    r: &mut Reader<'_>,
    sink: &mut dyn VehicleSink,
    counts: &mut SimulationCounts,
) -> Result<(), TraciError> {
    let len = r.command_length()?;
    let mut block = r.sub(len)?;
    let at = r.position();
    match block.u8()? {
        cmd::RESPONSE_SUBSCRIBE_VEHICLE => {
            let id = block.string()?;
            let n = block.u8()?;
            let (mut lane, mut position, mut speed) = ("", INVALID_DOUBLE, INVALID_DOUBLE);
            for _ in 0..n {
                let variable = block.u8()?;
                let status = block.u8()?;
                if status != 0 {
                    let message = block.typed_string()?;
                    return Err(TraciError::Rejected {
                        command: cmd::SUBSCRIBE_VEHICLE,
                        message: format!("{id}: {message}"),
                    });
                }
                match variable {
                    var::VEHICLE_LANE_ID => lane = block.typed_string()?,
                    var::VEHICLE_LANE_POSITION => position = block.typed_f64()?,
                    var::VEHICLE_SPEED => speed = block.typed_f64()?,
                    _ => block.skip_typed()?,
                }
            }
            sink.vehicle(id, lane, position, speed);
        }
        cmd::RESPONSE_SUBSCRIBE_SIMULATION => {
            let _id = block.string()?;
            let n = block.u8()?;
            for _ in 0..n {
                let variable = block.u8()?;
                let status = block.u8()?;
                if status != 0 {
                    let message = block.typed_string()?;
                    return Err(TraciError::Rejected {
                        command: cmd::SUBSCRIBE_SIMULATION,
                        message: message.to_owned(),
                    });
                }
                let nonneg = |v: i32| v.max(0) as u32;
                match variable {
                    var::SIM_TIME => counts.time = block.typed_f64()?,
                    var::SIM_DEPARTED_NUMBER => counts.departed = nonneg(block.typed_i32()?),
                    var::SIM_ARRIVED_IDS | var::SIM_DEPARTED_IDS => {
                        let at = block.position();
                        let found = block.u8()?;
                        if found != ty::STRINGLIST {
                            return Err(DecodeError::WrongType { at, expected: ty::STRINGLIST, found }.into());
                        }
                        let n = block.count(4)?;
                        for _ in 0..n {
                            let id = block.string()?;
                            if variable == var::SIM_ARRIVED_IDS {
                                sink.arrived(id);
                            } else {
                                sink.departed(id);
                            }
                        }
                        if variable == var::SIM_ARRIVED_IDS {
                            counts.arrived = n as u32;
                        }
                    }
                    var::SIM_STARTING_TELEPORT_NUMBER => counts.teleports = nonneg(block.typed_i32()?),
                    var::SIM_MIN_EXPECTED_NUMBER => counts.min_expected = nonneg(block.typed_i32()?),
                    var::SIM_COLLIDING_VEHICLES_NUMBER => counts.colliding = nonneg(block.typed_i32()?),
                    _ => block.skip_typed()?,
                }
            }
        }
        // Blocks of other subscriptions are skipped whole: every block has a length.
        0x90..=0x9f | 0xe0..=0xef => {}
        found => return Err(DecodeError::UnknownType { at, found }.into()),
    }
    Ok(())
}

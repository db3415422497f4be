// The C++ side of the libsumo bridge: plain calls into libsumo; a step's names and numbers go
// into flat C++ buffers that Rust reads in place (no copy, no call per value across the bridge).
#include "actor/src/libsumo/shim.h"
#include "actor/src/libsumo/ffi.rs.h"

#include <libsumo/libsumo.h>

#include <string>
#include <vector>

namespace drmarl {
namespace {
std::string own(rust::Str s) { return std::string(s.data(), s.size()); }

std::vector<std::string> own(rust::Slice<const rust::String> items) {
  std::vector<std::string> out;
  out.reserve(items.size());
  for (const auto &s : items) out.emplace_back(s.data(), s.size());
  return out;
}

}  // namespace

void start(rust::Slice<const rust::String> args) { libsumo::Simulation::start(own(args)); }

void close() { libsumo::Simulation::close(); }

rust::String version() { return rust::String(libsumo::Simulation::getVersion().second); }

void add_route(rust::Str id, rust::Slice<const rust::String> edges) { libsumo::Route::add(own(id), own(edges)); }

void add_departure(rust::Str id, rust::Str route, rust::Str type_id, rust::Str lane, rust::Str pos, rust::Str speed) {
  // The TraCI backend's ADD_FULL (traci::commands::queue_add_departure).
  libsumo::Vehicle::add(own(id), own(route), own(type_id), "now", own(lane), own(pos), own(speed), "current", "max",
                        "current", "", "", "", 0, 0);
}

void set_signal_state(rust::Str tls, rust::Str state) {
  libsumo::TrafficLight::setRedYellowGreenState(own(tls), own(state));
}

rust::String signal_state(rust::Str tls) { return rust::String(libsumo::TrafficLight::getRedYellowGreenState(own(tls))); }

std::unique_ptr<Collector> new_collector() { return std::make_unique<Collector>(); }

StepCounts Collector::step() {
  libsumo::Simulation::step();
  names_.clear();
  values_.clear();
  arrived_.clear();
  departed_.clear();
  for (const std::string &id : libsumo::Vehicle::getIDList()) {
    names_ += id;
    names_ += '\0';
    names_ += libsumo::Vehicle::getLaneID(id);
    names_ += '\0';
    values_.push_back(libsumo::Vehicle::getLanePosition(id));
    values_.push_back(libsumo::Vehicle::getSpeed(id));
  }
  for (const std::string &id : libsumo::Simulation::getArrivedIDList()) {
    arrived_ += id;
    arrived_ += '\0';
  }
  for (const std::string &id : libsumo::Simulation::getDepartedIDList()) {
    departed_ += id;
    departed_ += '\0';
  }
  StepCounts counts;
  counts.time = libsumo::Simulation::getTime();
  counts.departed = libsumo::Simulation::getDepartedNumber();
  counts.teleports = libsumo::Simulation::getStartingTeleportNumber();
  counts.min_expected = libsumo::Simulation::getMinExpectedNumber();
  counts.colliding = libsumo::Simulation::getCollidingVehiclesNumber();
  return counts;
}

rust::Slice<const std::uint8_t> Collector::names() const {
  return {reinterpret_cast<const std::uint8_t *>(names_.data()), names_.size()};
}

rust::Slice<const double> Collector::values() const { return {values_.data(), values_.size()}; }

rust::Slice<const std::uint8_t> Collector::arrived() const {
  return {reinterpret_cast<const std::uint8_t *>(arrived_.data()), arrived_.size()};
}

rust::Slice<const std::uint8_t> Collector::departed() const {
  return {reinterpret_cast<const std::uint8_t *>(departed_.data()), departed_.size()};
}
}  // namespace drmarl

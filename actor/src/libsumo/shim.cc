// The C++ side of the libsumo bridge: plain calls into libsumo, with names and numbers
// returned in flat buffers so that a step costs no allocation per vehicle on the Rust side.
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

void append(rust::Vec<std::uint8_t> &out, const std::string &s) {
  for (char c : s) out.push_back(static_cast<std::uint8_t>(c));
  out.push_back(0);
}
}  // namespace

void start(rust::Slice<const rust::String> args) { libsumo::Simulation::start(own(args)); }

void close() { libsumo::Simulation::close(); }

rust::String version() { return rust::String(libsumo::Simulation::getVersion().second); }

void add_route(rust::Str id, rust::Slice<const rust::String> edges) { libsumo::Route::add(own(id), own(edges)); }

void add_vehicle(rust::Str id, rust::Str route) {
  // The same attributes as the TraCI backend's vehicle.add (ADD_FULL).
  libsumo::Vehicle::add(own(id), own(route), "DEFAULT_VEHTYPE", "now", "best", "base", "max", "current", "max",
                        "current", "", "", "", 0, 0);
}

void set_signal_state(rust::Str tls, rust::Str state) {
  libsumo::TrafficLight::setRedYellowGreenState(own(tls), own(state));
}

rust::String signal_state(rust::Str tls) { return rust::String(libsumo::TrafficLight::getRedYellowGreenState(own(tls))); }

StepCounts step(rust::Vec<std::uint8_t> &names, rust::Vec<double> &values, rust::Vec<std::uint8_t> &arrived) {
  libsumo::Simulation::step();
  names.clear();
  values.clear();
  arrived.clear();
  for (const std::string &id : libsumo::Vehicle::getIDList()) {
    append(names, id);
    append(names, libsumo::Vehicle::getLaneID(id));
    values.push_back(libsumo::Vehicle::getLanePosition(id));
    values.push_back(libsumo::Vehicle::getSpeed(id));
  }
  for (const std::string &id : libsumo::Simulation::getArrivedIDList()) append(arrived, id);
  StepCounts counts;
  counts.time = libsumo::Simulation::getTime();
  counts.departed = libsumo::Simulation::getDepartedNumber();
  counts.teleports = libsumo::Simulation::getStartingTeleportNumber();
  counts.min_expected = libsumo::Simulation::getMinExpectedNumber();
  return counts;
}
}  // namespace drmarl

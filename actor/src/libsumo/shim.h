// A thin C++ shim over libsumo for the cxx bridge in ffi.rs.
#pragma once
#include "rust/cxx.h"
#include <cstdint>
#include <exception>

namespace rust {
namespace behavior {
// Catch every exception, not only std::exception, so that nothing unwinds into Rust.
template <typename Try, typename Fail>
static void trycatch(Try &&func, Fail &&fail) noexcept try {
  func();
} catch (const std::exception &e) {
  fail(e.what());
} catch (...) {
  fail("unknown C++ exception from libsumo");
}
}  // namespace behavior
}  // namespace rust

namespace drmarl {
struct StepCounts;

void start(rust::Slice<const rust::String> args);
void close();
rust::String version();
void add_route(rust::Str id, rust::Slice<const rust::String> edges);
void add_vehicle(rust::Str id, rust::Str route);
void set_signal_state(rust::Str tls, rust::Str state);
rust::String signal_state(rust::Str tls);
StepCounts step(rust::Vec<std::uint8_t> &names, rust::Vec<double> &values, rust::Vec<std::uint8_t> &arrived);
}  // namespace drmarl

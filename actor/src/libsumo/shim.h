// A thin C++ shim over libsumo for the cxx bridge in ffi.rs.
#pragma once
#include "rust/cxx.h"
#include <cstdint>
#include <exception>
#include <memory>
#include <string>
#include <vector>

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

// One step's samples, kept in C++ buffers that Rust reads in place.
class Collector {
 public:
  StepCounts step();
  rust::Slice<const std::uint8_t> names() const;
  rust::Slice<const double> values() const;
  rust::Slice<const std::uint8_t> arrived() const;
  rust::Slice<const std::uint8_t> departed() const;

 private:
  std::string names_;
  std::vector<double> values_;
  std::string arrived_;
  std::string departed_;
};

std::unique_ptr<Collector> new_collector();
void start(rust::Slice<const rust::String> args);
void close();
rust::String version();
void add_route(rust::Str id, rust::Slice<const rust::String> edges);
void add_departure(rust::Str id, rust::Str route, rust::Str type_id, rust::Str lane, rust::Str pos, rust::Str speed);
void set_signal_state(rust::Str tls, rust::Str state);
rust::String signal_state(rust::Str tls);
}  // namespace drmarl

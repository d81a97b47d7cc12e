// A header-only C++17 wrapper of manikin.h: the link as an RAII object (moved, never copied;
// detached by its destructor), results as std::optional, no exceptions (it compiles with
// -fno-exceptions; every call is noexcept, and the C library never lets a panic out).
#ifndef MANIKIN_HPP
#define MANIKIN_HPP

#include <cstddef>
#include <optional>
#include <utility>

#include "manikin.h"

namespace manikin {

// The name and meaning of a status ("MANIKIN_STATUS_...: ...").
inline const char *status_name(ManikinStatus s) noexcept { return manikin_status_name(s); }

// An attached driver; usable from the thread that attached it only.
class Link {
 public:
  // Attaches to the instance `prefix`; on failure nullopt, `*status` (if given) says why and
  // `error` (if given, `error_len` bytes) gets the sentence.
  static std::optional<Link> attach(const char *prefix, ManikinStatus *status = nullptr,
                                    char *error = nullptr, std::size_t error_len = 0,
                                    const ManikinConfig *config = nullptr) noexcept {
    ManikinLink *raw = nullptr;
    ManikinStatus s = manikin_attach(prefix, config, &raw, error, error_len);
    if (status) *status = s;
    if (s != MANIKIN_STATUS_OK) return std::nullopt;
    return Link(raw);
  }

  Link(const Link &) = delete;
  Link &operator=(const Link &) = delete;
  Link(Link &&other) noexcept : raw_(std::exchange(other.raw_, nullptr)) {}
  Link &operator=(Link &&other) noexcept {
    if (this != &other) {
      reset();
      raw_ = std::exchange(other.raw_, nullptr);
    }
    return *this;
  }
  ~Link() { reset(); }

  // What to render now (zero force from the watchdog included); nullopt if the take failed, in
  // which case the device renders zero force.
  std::optional<ManikinCommand> take(uint64_t now_ns = 0) noexcept {
    ManikinCommand c;
    if (manikin_take_command(raw_, now_ns, &c) != MANIKIN_STATUS_OK) return std::nullopt;
    return c;
  }

  // Publishes the measured state; the seq sent, or nullopt (then `*status` says why).
  std::optional<uint64_t> publish(const ManikinDeviceState &state,
                                  ManikinStatus *status = nullptr) noexcept {
    uint64_t seq = 0;
    ManikinStatus s = manikin_publish(raw_, &state, &seq);
    if (status) *status = s;
    if (s != MANIKIN_STATUS_OK) return std::nullopt;
    return seq;
  }

  // Whether a command event arrived within `timeout_ns`.
  bool wait(uint64_t timeout_ns) noexcept {
    return manikin_wait_command(raw_, timeout_ns) == MANIKIN_STATUS_OK;
  }

  // The link's counters, or nullopt.
  std::optional<ManikinStats> stats() noexcept {
    ManikinStats s;
    if (manikin_stats(raw_, &s) != MANIKIN_STATUS_OK) return std::nullopt;
    return s;
  }

  // Once per period (removes dead nodes when due).
  void housekeeping(uint64_t now_ns = 0) noexcept { manikin_housekeeping(raw_, now_ns); }

  // The C handle, for the functions not wrapped here.
  ManikinLink *raw() noexcept { return raw_; }

 private:
  explicit Link(ManikinLink *raw) noexcept : raw_(raw) {}
  void reset() noexcept {
    if (raw_) manikin_detach(raw_);
    raw_ = nullptr;
  }
  ManikinLink *raw_ = nullptr;
};

}  // namespace manikin

#endif  // MANIKIN_HPP

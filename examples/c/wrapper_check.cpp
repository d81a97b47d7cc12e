// Exercises capi/include/manikin.hpp without a service: attach, take (no command yet: zero force),
// publish, a second attach refused, the first moved and destroyed (detached).
//   wrapper_check PREFIX    (exit 0 when every check holds)
#include <cstdio>

#include "manikin.hpp"

static int fail(const char *what) {
  std::printf("FAILED: %s\n", what);
  return 1;
}

int main(int argc, char **argv) {
  if (argc < 2) return fail("usage: wrapper_check PREFIX");
  {
    ManikinStatus status;
    char why[256];
    std::optional<manikin::Link> link = manikin::Link::attach(argv[1], &status, why, sizeof why);
    if (!link) return std::printf("attach: %s: %s\n", manikin::status_name(status), why), 1;
    std::optional<ManikinCommand> c = link->take();
    if (!c || c->source != MANIKIN_COMMAND_SOURCE_NONE || c->wrench[2] != 0.0)
      return fail("a take before any command renders zero force");
    ManikinDeviceState state = {};
    state.pose.rotation_xyzw[3] = 1.0;
    std::optional<uint64_t> seq = link->publish(state);
    if (!seq || *seq != 1) return fail("the first state has seq 1");
    state.pose.rotation_xyzw[3] = 2.0;  // not a unit quaternion
    if (link->publish(state, &status) || status != MANIKIN_STATUS_ERR_INVALID)
      return fail("a non-unit quaternion is refused");
    std::optional<manikin::Link> second = manikin::Link::attach(argv[1], &status);
    if (second) return fail("a second driver is refused");
    std::printf("second: %s\n", manikin::status_name(status));
    manikin::Link moved = std::move(*link);
    std::optional<ManikinStats> s = moved.stats();
    if (!s || s->last_seq != 1) return fail("the moved link keeps its counters");
  }  // detached here
  std::printf("ok\n");
  return 0;
}

/* A device driver in C against manikin's C ABI (capi/include/manikin.h), in the shape of a vendor
 * SDK's 1 kHz servo callback: each period it takes the newest wrench command (zero force when the
 * watchdog says so), renders it on a simulated device, reads the device's pose and publishes it.
 * The simulated device starts where the manikin's hand is (the first command's hand_pose) and the
 * operator pushes it 2 cm down over a second, then traces a 1 cm circle.
 *
 *   driver PREFIX [SECONDS [LOG.csv]]    (SECONDS 0 or absent: until SIGINT/SIGTERM)
 *
 * Build: cc -I capi/include examples/c/driver.c target/debug/libmanikin_capi.a -lm -lpthread -ldl
 * Exit status: 0 done, 2 attach refused (its status named on stderr), 3 publish/take failed. */
#define _POSIX_C_SOURCE 200809L /* clock_nanosleep */
#include "manikin.h"

#include <math.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <time.h>

static volatile sig_atomic_t stop_requested;
static void on_signal(int sig) { (void)sig; stop_requested = 1; }

static void sleep_until(uint64_t ns) {
  struct timespec t = {(time_t)(ns / 1000000000u), (long)(ns % 1000000000u)};
  while (clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &t, NULL) != 0 && !stop_requested) {
  }
}

int main(int argc, char **argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: %s PREFIX [SECONDS [LOG.csv]]\n", argv[0]);
    return 1;
  }
  double seconds = argc > 2 ? atof(argv[2]) : 0.0;
  FILE *log = argc > 3 ? fopen(argv[3], "w") : NULL;
  signal(SIGINT, on_signal);
  signal(SIGTERM, on_signal);

  ManikinConfig config = manikin_config_default(); /* 1 kHz, watchdog after 3 periods */
  ManikinLink *link = NULL;
  char why[512];
  ManikinStatus s = manikin_attach(argv[1], &config, &link, why, sizeof why);
  if (s != MANIKIN_STATUS_OK) {
    fprintf(stderr, "driver: %s\ndriver: %s\n", manikin_status_name(s), why);
    return 2;
  }
  ManikinStats stats;
  manikin_stats(link, &stats);
  if (log) fprintf(log, "t_ns,seq,source,device_seq,own,age_ns,fx,fy,fz,flags\n");

  const uint64_t period = config.period_ns;
  const uint64_t t0 = manikin_now_ns();
  uint64_t deadline = t0 + period, seq = 0, echoed = 0, fresh = 0, zero_force = 0;
  int started = 0, status = 0;
  double start[3] = {0, 0, 0}, t_started = 0;
  double rendered[6] = {0, 0, 0, 0, 0, 0};
  ManikinDeviceState state = {0};
  state.pose.rotation_xyzw[3] = 1.0;
  while (!stop_requested && (seconds <= 0 || (deadline - t0) * 1e-9 < seconds)) {
    sleep_until(deadline);
    uint64_t now = manikin_now_ns();
    ManikinCommand c; /* zero force if the take fails */
    s = manikin_take_command(link, now, &c);
    if (s != MANIKIN_STATUS_OK) {
      fprintf(stderr, "driver: take: %s\n", manikin_status_name(s));
      status = 3;
      break;
    }
    int own = c.has_command && c.command.device_session == stats.session && c.command.device_seq > 0;
    if (c.source == MANIKIN_COMMAND_SOURCE_FRESH) {
      fresh++;
      if (own && c.command.device_seq <= seq) echoed++;
    }
    if (c.source != MANIKIN_COMMAND_SOURCE_FRESH && c.source != MANIKIN_COMMAND_SOURCE_HELD) zero_force++;
    /* Render: the vendor SDK's set_force(c.wrench) (zero unless FRESH or HELD). */
    for (int i = 0; i < 6; i++) rendered[i] = c.wrench[i];
    if (!started && c.has_command) { /* the device starts where the manikin's hand is */
      for (int i = 0; i < 3; i++) start[i] = c.command.hand_pose.position_m[i];
      state.pose = c.command.hand_pose;
      t_started = (now - t0) * 1e-9;
      started = 1;
    }
    if (started) { /* read the device (the SDK's get_position): the operator's push and circle */
      double t = (now - t0) * 1e-9 - t_started, w = 3.14159265358979323846; /* 0.5 Hz */
      state.timestamp_ns = now;
      state.pose.position_m[0] = start[0];
      state.pose.position_m[1] = start[1] + 0.01 * sin(w * t);
      state.pose.position_m[2] = start[2] - 0.02 * (t < 1.0 ? t : 1.0) + 0.01 * (cos(w * t) - 1);
      state.twist[1] = 0.01 * w * cos(w * t);
      state.twist[2] = (t < 1.0 ? -0.02 : 0.0) - 0.01 * w * sin(w * t);
      for (int i = 0; i < 6; i++) state.applied_wrench[i] = rendered[i];
      s = manikin_publish(link, &state, &seq);
      if (s != MANIKIN_STATUS_OK) {
        fprintf(stderr, "driver: publish: %s\n", manikin_status_name(s));
        status = 3;
        break;
      }
    }
    if (log)
      fprintf(log, "%llu,%llu,%u,%llu,%d,%llu,%.6f,%.6f,%.6f,%u\n", (unsigned long long)now,
              (unsigned long long)seq, (unsigned)c.source, (unsigned long long)c.command.device_seq,
              own, (unsigned long long)c.age_ns, rendered[0], rendered[1], rendered[2], c.command.flags);
    manikin_housekeeping(link, now);
    deadline += period;
    uint64_t after = manikin_now_ns();
    if (after > deadline) deadline += ((after - deadline) / period + 1) * period; /* skip missed */
  }
  manikin_stats(link, &stats);
  printf("{\"published\": %llu, \"fresh\": %llu, \"echoed\": %llu, \"zero_force_periods\": %llu, "
         "\"watchdog_trips\": %llu, \"rejected\": %llu}\n",
         (unsigned long long)seq, (unsigned long long)fresh, (unsigned long long)echoed,
         (unsigned long long)zero_force, (unsigned long long)stats.watchdog_trips,
         (unsigned long long)stats.rejected_commands);
  if (log) fclose(log);
  manikin_detach(link);
  return status;
}

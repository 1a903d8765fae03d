// The machine's real-time floor: what a 100 Hz loop that does nothing but spin for a fixed
// time per tick sees on this machine, under the same scheduling as the agent's loop thread
// (SCHED_FIFO 80, absolute-time sleeps). A tick that takes longer than the deadline although
// its work is a fixed spin was interrupted from outside the process: by the kernel or, on a
// virtual machine, by the hypervisor (steal time). Prints one JSON object.
//
//   gcc -O2 -o rt_floor edge/bench/rt_floor.c && ./rt_floor SECONDS [WORK_US] [DEADLINE_US]
#define _GNU_SOURCE
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>

static double now_s(void) {
  struct timespec t;
  clock_gettime(CLOCK_MONOTONIC, &t);
  return t.tv_sec + t.tv_nsec * 1e-9;
}

// The "steal" and "irq+softirq" columns of the aggregate cpu line of /proc/stat, in ticks.
static int read_stat(unsigned long long *steal, unsigned long long *irq) {
  FILE *f = fopen("/proc/stat", "r");
  if (!f) return -1;
  unsigned long long v[10] = {0};
  int n = fscanf(f, "cpu %llu %llu %llu %llu %llu %llu %llu %llu", &v[0], &v[1], &v[2], &v[3], &v[4],
                 &v[5], &v[6], &v[7]);
  fclose(f);
  if (n < 8) return -1;
  *irq = v[5] + v[6];
  *steal = v[7];
  return 0;
}

static int cmp(const void *a, const void *b) {
  double x = *(const double *)a, y = *(const double *)b;
  return (x > y) - (x < y);
}

int main(int argc, char **argv) {
  if (argc < 2) {
    fprintf(stderr, "usage: %s SECONDS [WORK_US=1500] [DEADLINE_US=10000]\n", argv[0]);
    return 2;
  }
  double seconds = atof(argv[1]);
  double work = (argc > 2 ? atof(argv[2]) : 1500.0) * 1e-6;
  double deadline = (argc > 3 ? atof(argv[3]) : 10000.0) * 1e-6;
  const double period = 0.01;
  long n = (long)(seconds / period);
  if (n <= 0) {
    fprintf(stderr, "SECONDS must be positive\n");
    return 2;
  }
  double *took = calloc((size_t)n, sizeof(double));
  if (!took) return 1;
  struct sched_param sp = {.sched_priority = 80};
  int fifo = sched_setscheduler(0, SCHED_FIFO, &sp) == 0;
  int locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
  unsigned long long st0 = 0, irq0 = 0, st1 = 0, irq1 = 0;
  read_stat(&st0, &irq0);
  long misses = 0, late = 0;
  struct timespec next;
  clock_gettime(CLOCK_MONOTONIC, &next);
  double start = now_s();
  for (long i = 0; i < n; i++) {
    next.tv_nsec += 10000000L;
    if (next.tv_nsec >= 1000000000L) {
      next.tv_nsec -= 1000000000L;
      next.tv_sec += 1;
    }
    clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &next, NULL);
    double t0 = now_s();
    if (t0 - (start + (i + 1) * period) > period) late++;
    while (now_s() - t0 < work) {
    }
    took[i] = now_s() - t0;
    if (took[i] > deadline) misses++;
  }
  read_stat(&st1, &irq1);
  qsort(took, (size_t)n, sizeof(double), cmp);
  printf("{\"ticks\": %ld, \"work_us\": %.0f, \"deadline_us\": %.0f, \"sched_fifo\": %s, \"mlockall\": %s, "
         "\"deadline_misses\": %ld, \"late_starts\": %ld, \"tick_p50_us\": %.0f, \"tick_p99_us\": %.0f, "
         "\"tick_max_us\": %.0f, \"steal_ticks\": %llu, \"irq_ticks\": %llu}\n",
         n, work * 1e6, deadline * 1e6, fifo ? "true" : "false", locked ? "true" : "false", misses, late,
         took[n / 2] * 1e6, took[(long)(n * 0.99)] * 1e6, took[n - 1] * 1e6, st1 - st0, irq1 - irq0);
  free(took);
  return 0;
}

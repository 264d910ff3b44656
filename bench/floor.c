/* The floor of the real-time cycle: dmcd's absolute-deadline loop with nothing (or a
 * fixed busy-spin) inside it, in C. Compiled and run by bench/bench_floor.py:
 *
 *     floor PERIOD_NS SPIN_NS DEADLINES PRIORITY OUTFILE
 *
 * Sets SCHED_FIFO PRIORITY (0: leave the scheduler alone) and mlockall(MCL_CURRENT |
 * MCL_FUTURE), warning on stderr when not permitted, then waits for DEADLINES deadlines
 * t0 + k*PERIOD_NS (t0 one period after the start) with clock_nanosleep(CLOCK_MONOTONIC,
 * TIMER_ABSTIME), skipping the deadlines already passed exactly as
 * dmcd.runtime.clock.RealTimeClock.wait_next does. After each wake it spins SPIN_NS.
 * Writes each cycle's jitter (wake - deadline, ns, native int64) to OUTFILE and one JSON
 * line of counters to stdout; cycles + skipped == DEADLINES.
 */
#define _GNU_SOURCE
#include <errno.h>
#include <inttypes.h>
#include <sched.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <sys/mman.h>
#include <time.h>

#define NS_PER_S 1000000000LL

static int64_t now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (int64_t)ts.tv_sec * NS_PER_S + ts.tv_nsec;
}

static void sleep_until(int64_t deadline)
{
    struct timespec ts = {.tv_sec = deadline / NS_PER_S, .tv_nsec = deadline % NS_PER_S};
    int rc;
    /* clock_nanosleep returns the error itself; EINTR resumes to the same absolute deadline */
    while ((rc = clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &ts, NULL)) == EINTR) {
    }
    if (rc != 0) {
        fprintf(stderr, "clock_nanosleep: %s\n", strerror(rc));
        exit(1);
    }
}

static int64_t parse(const char *s, const char *what)
{
    char *end;
    errno = 0;
    long long v = strtoll(s, &end, 10);
    if (errno || *end || v < 0) {
        fprintf(stderr, "bad %s: %s\n", what, s);
        exit(2);
    }
    return (int64_t)v;
}

int main(int argc, char **argv)
{
    if (argc != 6) {
        fprintf(stderr, "usage: %s PERIOD_NS SPIN_NS DEADLINES PRIORITY OUTFILE\n", argv[0]);
        return 2;
    }
    int64_t period = parse(argv[1], "PERIOD_NS");
    int64_t spin = parse(argv[2], "SPIN_NS");
    int64_t n = parse(argv[3], "DEADLINES");
    int priority = (int)parse(argv[4], "PRIORITY");
    if (period <= 0 || n <= 0) {
        fprintf(stderr, "PERIOD_NS and DEADLINES must be > 0\n");
        return 2;
    }

    int fifo = 0;
    if (priority > 0) {
        struct sched_param sp = {.sched_priority = priority};
        if (sched_setscheduler(0, SCHED_FIFO, &sp) == 0)
            fifo = priority;
        else
            fprintf(stderr, "warning: SCHED_FIFO %d not permitted (%s): normal scheduling\n",
                    priority, strerror(errno));
    }
    int locked = mlockall(MCL_CURRENT | MCL_FUTURE) == 0;
    if (!locked)
        fprintf(stderr, "warning: mlockall failed (%s): memory not locked\n", strerror(errno));

    int64_t *jitter = malloc((size_t)n * sizeof *jitter);
    if (jitter == NULL) {
        fprintf(stderr, "out of memory for %" PRId64 " cycles\n", n);
        return 1;
    }
    /* touch every page now, not inside the loop (a no-op for mlockall's sake if locked) */
    memset(jitter, 0, (size_t)n * sizeof *jitter);

    int64_t cycles = 0, skipped = 0, overruns = 0;
    int64_t t0 = now_ns() + period; /* cycle 0 is due one period from now */
    int64_t k = -1;                 /* the cycle last run */
    for (;;) {
        int64_t next = k + 1;
        int64_t deadline = t0 + next * period; /* a product, never a running sum */
        int64_t skip = 0;
        int64_t now = now_ns();
        if (now > deadline) {
            int64_t k_next = (now - t0) / period + 1; /* the first deadline after now */
            skip = k_next - next;
            next = k_next;
            deadline = t0 + next * period;
        }
        if (next >= n) { /* the end: count only the skipped deadlines among the first n */
            skipped += skip - (next - n);
            break;
        }
        sleep_until(deadline);
        int64_t start = now_ns();
        jitter[cycles++] = start - deadline;
        if (skip) {
            overruns++;
            skipped += skip;
        }
        k = next;
        while (spin && now_ns() - start < spin) {
        }
    }

    FILE *out = fopen(argv[5], "wb");
    if (out == NULL || fwrite(jitter, sizeof *jitter, (size_t)cycles, out) != (size_t)cycles ||
        fclose(out) != 0) {
        fprintf(stderr, "cannot write %s: %s\n", argv[5], strerror(errno));
        return 1;
    }
    char fifo_json[16] = "null";
    if (fifo)
        snprintf(fifo_json, sizeof fifo_json, "%d", fifo);
    printf("{\"cycles\": %" PRId64 ", \"skipped\": %" PRId64 ", \"overruns\": %" PRId64
           ", \"fifo_priority\": %s, \"memory_locked\": %s}\n",
           cycles, skipped, overruns, fifo_json, locked ? "true" : "false");
    free(jitter);
    return 0;
}

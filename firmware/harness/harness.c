/*
 * cip_harness: the firmware core on a pseudo-terminal, with hal.h implemented on the
 * host over a simulated rig. It prints the path a host opens (the pty slave, or the
 * symlink of --link) on one flushed line of stdout, then runs the firmware's loop:
 * the device clock is CLOCK_MONOTONIC in microseconds (slipping while the harness
 * itself is descheduled, see --clock), the loop waits for the link or the next 1 ms
 * tick (pselect, then clock_nanosleep to the absolute deadline), and every tick the
 * HAL advances the rig by 1 ms:
 *   - the step pulses of the tick move the cart (steps_per_m); the cart encoder reads
 *     the cart position at cart_counts_per_m, on a 32-bit counter;
 *   - the pendulum follows the paper's model driven by the cart's velocity changes
 *     (harness/pendulum.c), or is held still (--pendulum fixed); its encoder is a
 *     16-bit counter, so the firmware's extension to 32 bits is exercised; --clamp
 *     holds it at its initial state until the outputs are first enabled;
 *   - the end-stop switches are active at |x| >= --end-stop-m;
 *   - faults on request: the driver's fault input, a transmitter stall, a motor stall.
 * SIGINT and SIGTERM end it with exit code 0 (--stats: counters on stderr); a bad
 * option exits with code 2.
 */
#include <errno.h>
#include <fcntl.h>
#include <math.h>
#include <sys/select.h>
#include <signal.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include "../core/cip_codec.h"
#include "../core/cip_firmware.h"
#include "../hal.h"
#include "pendulum.h"

#define PI 3.14159265358979323846

typedef struct {
    const char *link;
    double x0_m, theta0_rad, rate0_rad_s;
    int fixed_pendulum;
    int clamp;
    double end_stop_m;
    uint32_t start_us;
    long long cart_offset, pendulum_offset;
    uint32_t cart_counts_per_m, pendulum_counts_per_rev, steps_per_m;
    uint32_t late_us;
    double fault_at_s, fault_clear_at_s;
    double stall_at_s, stall_ms;
    double motor_stall_at_s;
    double duration_s;
    int wall_clock;
    int stats;
} options_t;

/* A tick that starts this much after its deadline moves the device clock back to this
 * lateness: the harness process was descheduled, which a microcontroller never is. */
#define SLIP_AFTER_US 1500LL

static options_t opt;
static volatile sig_atomic_t stop_requested;
static int master_fd = -1, slave_fd = -1;
static long long wall_base_ns; /* host time of device time start_us */
static long long slipped_us;

/* the simulated rig */
static pendulum_t pend;
static long long steps_issued;   /* unwrapped */
static long long motor_steps;    /* steps that moved the cart */
static double cart_velocity_m_s; /* over the current tick */
static int driver_enabled;
static int clamp_released;
static long long tx_discarded;

/* host frames seen by the device side, for --stats */
static cip_framer_t spy_framer;
static long long host_frames, host_bad_frames, host_seq_gaps, host_seq_lost;
static int host_seq_started;
static uint32_t host_last_seq;

static long long now_ns(void)
{
    struct timespec ts;
    clock_gettime(CLOCK_MONOTONIC, &ts);
    return (long long)ts.tv_sec * 1000000000LL + ts.tv_nsec;
}

/* Device time since boot, unwrapped (us). */
static long long device_us(void)
{
    return (now_ns() - wall_base_ns) / 1000;
}

static double elapsed_s(void)
{
    return (double)device_us() * 1e-6;
}

static int in_window(double at, double until)
{
    double t = elapsed_s();
    return at >= 0.0 && t >= at && !(until >= 0.0 && t >= until);
}

static double cart_x(void)
{
    return opt.x0_m + (double)motor_steps / (double)opt.steps_per_m;
}

/* ---- hal.h ---------------------------------------------------------------------------- */

uint32_t hal_time_us(void)
{
    return opt.start_us + (uint32_t)(unsigned long long)device_us();
}

uint32_t hal_encoder_read(hal_encoder_t which)
{
    if (which == HAL_ENCODER_CART) {
        double counts = floor(cart_x() * opt.cart_counts_per_m + 0.5);
        return (uint32_t)((long long)counts + opt.cart_offset);
    }
    double per_rad = opt.pendulum_counts_per_rev / (2.0 * PI);
    double counts = floor(pend.theta * per_rad + 0.5);
    return (uint32_t)((long long)counts + opt.pendulum_offset) & 0xFFFFu;
}

unsigned hal_encoder_bits(hal_encoder_t which)
{
    return which == HAL_ENCODER_CART ? 32u : 16u;
}

void hal_step_output(int32_t steps, int32_t rate_millisteps_s)
{
    /* Called once per tick: the rig advances by that tick. */
    int stalled = in_window(opt.motor_stall_at_s, -1.0);
    double v = stalled ? 0.0 : (rate_millisteps_s / 1000.0) * (1.0 / opt.steps_per_m);
    steps_issued += steps;
    if (!stalled)
        motor_steps += steps;
    if (opt.clamp && !clamp_released) {
        if (!driver_enabled)
            return; /* the pendulum is held at its initial state */
        clamp_released = 1;
    }
    if (!opt.fixed_pendulum) {
        pendulum_kick(&pend, v - cart_velocity_m_s);
        pendulum_rk4(&pend, CIP_TICK_US * 1e-6);
    }
    cart_velocity_m_s = v;
}

void hal_driver_enable(int on)
{
    driver_enabled = on;
}

int hal_end_stop_neg(void)
{
    return cart_x() <= -opt.end_stop_m;
}

int hal_end_stop_pos(void)
{
    return cart_x() >= opt.end_stop_m;
}

int hal_driver_fault(void)
{
    return in_window(opt.fault_at_s, opt.fault_clear_at_s);
}

static void spy(const uint8_t *buf, size_t n)
{
    uint8_t payload[CIP_MAX_DECODED_BYTES];
    size_t pn;
    for (size_t i = 0; i < n; i++) {
        if (cip_framer_push(&spy_framer, buf[i]) != CIP_FRAMER_FRAME)
            continue;
        if (cip_unframe(spy_framer.buf, spy_framer.done, payload, &pn) != CIP_OK) {
            host_bad_frames++;
            continue;
        }
        uint32_t seq = cip_get_u32(payload + 2);
        host_frames++;
        if (host_seq_started && cip_diff_u32(seq, host_last_seq) > 1) {
            host_seq_gaps++;
            host_seq_lost += cip_diff_u32(seq, host_last_seq) - 1;
        }
        if (!host_seq_started || cip_diff_u32(seq, host_last_seq) > 0)
            host_last_seq = seq;
        host_seq_started = 1;
    }
}

size_t hal_uart_read(uint8_t *buf, size_t cap)
{
    ssize_t n = read(master_fd, buf, cap);
    if (n <= 0)
        return 0; /* EAGAIN, or EIO while no host has the slave open */
    spy(buf, (size_t)n);
    return (size_t)n;
}

size_t hal_uart_write(const uint8_t *buf, size_t n)
{
    if (opt.stall_ms > 0.0 && in_window(opt.stall_at_s, opt.stall_at_s + opt.stall_ms / 1e3)) {
        tx_discarded += (long long)n; /* the transmitter is stalled: bytes are lost */
        return n;
    }
    ssize_t w = write(master_fd, buf, n);
    return w > 0 ? (size_t)w : 0;
}

void hal_watchdog_kick(void)
{
}

/* ---- the pty and the loop ----------------------------------------------------------- */

static void on_signal(int sig)
{
    (void)sig;
    stop_requested = 1;
}

static int open_pty(const char **path)
{
    struct termios tio;
    master_fd = posix_openpt(O_RDWR | O_NOCTTY);
    if (master_fd < 0 || grantpt(master_fd) != 0 || unlockpt(master_fd) != 0)
        return -1;
    *path = ptsname(master_fd);
    if (!*path)
        return -1;
    /* Held open so that the master never sees a hang-up while no host is connected. */
    slave_fd = open(*path, O_RDWR | O_NOCTTY);
    if (slave_fd < 0 || tcgetattr(slave_fd, &tio) != 0)
        return -1;
    tio.c_iflag &= ~(tcflag_t)(IGNBRK | BRKINT | PARMRK | ISTRIP | INLCR | IGNCR | ICRNL | IXON);
    tio.c_oflag &= ~(tcflag_t)OPOST;
    tio.c_lflag &= ~(tcflag_t)(ECHO | ECHONL | ICANON | ISIG | IEXTEN);
    tio.c_cflag &= ~(tcflag_t)(CSIZE | PARENB);
    tio.c_cflag |= CS8;
    if (tcsetattr(slave_fd, TCSANOW, &tio) != 0)
        return -1;
    int flags = fcntl(master_fd, F_GETFL);
    return fcntl(master_fd, F_SETFL, flags | O_NONBLOCK);
}

static void usage(FILE *to)
{
    fprintf(to,
            "usage: cip_harness [options]\n"
            "  --link PATH                 symlink to the pty slave (printed instead of it)\n"
            "  --initial X,XDOT,TH,THDOT   initial state (m, m/s, rad, rad/s); the cart\n"
            "                              starts at rest whatever XDOT says (default 0)\n"
            "  --pendulum model|fixed      the paper's pendulum model (default) or held still\n"
            "  --clamp                     hold the pendulum at its initial state until the\n"
            "                              outputs are first enabled (the paper's clamp)\n"
            "  --end-stop-m M              end-stop switches at |x| >= M (default 0.5)\n"
            "  --start-time-us N           device time at boot (e.g. 4294000000 to wrap)\n"
            "  --cart-count-offset N       added to the cart counter (power-on position)\n"
            "  --pendulum-count-offset N   added to the pendulum counter\n"
            "  --cart-counts-per-m N       (default 80000)\n"
            "  --pendulum-counts-per-rev N (default 1024)\n"
            "  --steps-per-m N             (default 80000)\n"
            "  --late-us N                 a tick later than this is LATE_TICK (default 500)\n"
            "  --driver-fault-at S         the driver's fault input active from S s on\n"
            "  --driver-fault-clear-at S   ... and inactive again from S s on\n"
            "  --stall AT_S,FOR_MS         the transmitter sends nothing for FOR_MS ms\n"
            "  --motor-stall-at S          from S s on the motor loses every step\n"
            "  --duration S                exit after S seconds (default: run until a signal)\n"
            "  --clock slip|wall           slip (default): while the harness itself is\n"
            "                              descheduled for more than 1.5 ms the device clock\n"
            "                              waits for it, as a microcontroller never stalls;\n"
            "                              wall: the device clock is the host's, late ticks\n"
            "                              run back to back\n"
            "  --stats                     counters on stderr at exit\n");
}

static int parse_double(const char *name, const char *text, double *out, double low)
{
    char *end;
    double v = strtod(text, &end);
    if (*text == 0 || *end != 0 || !isfinite(v) || v < low) {
        fprintf(stderr, "cip_harness: error: %s = %s must be a finite number >= %g\n", name,
                text, low);
        return -1;
    }
    *out = v;
    return 0;
}

static int parse_int(const char *name, const char *text, long long *out, long long low,
                     long long high)
{
    char *end;
    errno = 0;
    long long v = strtoll(text, &end, 10);
    if (*text == 0 || *end != 0 || errno != 0 || v < low || v > high) {
        fprintf(stderr, "cip_harness: error: %s = %s must be an integer in [%lld, %lld]\n",
                name, text, low, high);
        return -1;
    }
    *out = v;
    return 0;
}

static int known_option(const char *a)
{
    static const char *const with_value[] = {
        "--link", "--initial", "--pendulum", "--end-stop-m", "--start-time-us",
        "--cart-count-offset", "--pendulum-count-offset", "--cart-counts-per-m",
        "--pendulum-counts-per-rev", "--steps-per-m", "--late-us", "--driver-fault-at",
        "--driver-fault-clear-at", "--stall", "--motor-stall-at", "--duration", "--clock"};
    for (size_t i = 0; i < sizeof with_value / sizeof with_value[0]; i++)
        if (strcmp(a, with_value[i]) == 0)
            return 1;
    return 0;
}

static int parse_args(int argc, char **argv)
{
    long long v;
    opt.end_stop_m = 0.5;
    opt.cart_counts_per_m = 80000;
    opt.pendulum_counts_per_rev = 1024;
    opt.steps_per_m = 80000;
    opt.late_us = 500;
    opt.fault_at_s = opt.fault_clear_at_s = opt.stall_at_s = opt.motor_stall_at_s = -1.0;
    opt.duration_s = -1.0;
    for (int i = 1; i < argc; i++) {
        const char *a = argv[i];
        const char *val = i + 1 < argc ? argv[i + 1] : NULL;
        int takes = 1, rc = 0;
        if (strcmp(a, "--help") == 0) {
            usage(stdout);
            exit(0);
        } else if (strcmp(a, "--stats") == 0) {
            opt.stats = 1;
            takes = 0;
        } else if (strcmp(a, "--clamp") == 0) {
            opt.clamp = 1;
            takes = 0;
        } else if (!known_option(a)) {
            fprintf(stderr, "cip_harness: error: unknown option %s\n", a);
            usage(stderr);
            return -1;
        } else if (!val) {
            fprintf(stderr, "cip_harness: error: %s needs a value\n", a);
            return -1;
        } else if (strcmp(a, "--clock") == 0) {
            if (strcmp(val, "slip") != 0 && strcmp(val, "wall") != 0) {
                fprintf(stderr, "cip_harness: error: --clock %s must be slip or wall\n", val);
                return -1;
            }
            opt.wall_clock = strcmp(val, "wall") == 0;
        } else if (strcmp(a, "--link") == 0) {
            opt.link = val;
        } else if (strcmp(a, "--initial") == 0) {
            double xd;
            if (sscanf(val, "%lf,%lf,%lf,%lf", &opt.x0_m, &xd, &opt.theta0_rad,
                       &opt.rate0_rad_s) != 4 ||
                !isfinite(opt.x0_m) || !isfinite(opt.theta0_rad) || !isfinite(opt.rate0_rad_s)) {
                fprintf(stderr, "cip_harness: error: --initial %s must be 4 finite numbers "
                                "x,x_dot,theta,theta_dot (m, m/s, rad, rad/s)\n", val);
                return -1;
            }
        } else if (strcmp(a, "--pendulum") == 0) {
            if (strcmp(val, "model") != 0 && strcmp(val, "fixed") != 0) {
                fprintf(stderr, "cip_harness: error: --pendulum %s must be model or fixed\n",
                        val);
                return -1;
            }
            opt.fixed_pendulum = strcmp(val, "fixed") == 0;
        } else if (strcmp(a, "--end-stop-m") == 0) {
            rc = parse_double(a, val, &opt.end_stop_m, 0.0);
        } else if (strcmp(a, "--start-time-us") == 0) {
            rc = parse_int(a, val, &v, 0, 0xFFFFFFFFLL);
            opt.start_us = (uint32_t)v;
        } else if (strcmp(a, "--cart-count-offset") == 0) {
            rc = parse_int(a, val, &opt.cart_offset, -0x80000000LL, 0x7FFFFFFFLL);
        } else if (strcmp(a, "--pendulum-count-offset") == 0) {
            rc = parse_int(a, val, &opt.pendulum_offset, -0x8000LL, 0x7FFFLL);
        } else if (strcmp(a, "--cart-counts-per-m") == 0) {
            rc = parse_int(a, val, &v, 1, 0xFFFFFFFFLL);
            opt.cart_counts_per_m = (uint32_t)v;
        } else if (strcmp(a, "--pendulum-counts-per-rev") == 0) {
            rc = parse_int(a, val, &v, 1, 0xFFFFFFFFLL);
            opt.pendulum_counts_per_rev = (uint32_t)v;
        } else if (strcmp(a, "--steps-per-m") == 0) {
            rc = parse_int(a, val, &v, 1, 0xFFFFFFFFLL);
            opt.steps_per_m = (uint32_t)v;
        } else if (strcmp(a, "--late-us") == 0) {
            rc = parse_int(a, val, &v, 0, 1000000);
            opt.late_us = (uint32_t)v;
        } else if (strcmp(a, "--driver-fault-at") == 0) {
            rc = parse_double(a, val, &opt.fault_at_s, 0.0);
        } else if (strcmp(a, "--driver-fault-clear-at") == 0) {
            rc = parse_double(a, val, &opt.fault_clear_at_s, 0.0);
        } else if (strcmp(a, "--motor-stall-at") == 0) {
            rc = parse_double(a, val, &opt.motor_stall_at_s, 0.0);
        } else if (strcmp(a, "--duration") == 0) {
            rc = parse_double(a, val, &opt.duration_s, 0.0);
        } else if (strcmp(a, "--stall") == 0) {
            if (sscanf(val, "%lf,%lf", &opt.stall_at_s, &opt.stall_ms) != 2 ||
                !(opt.stall_at_s >= 0.0) || !(opt.stall_ms >= 0.0)) {
                fprintf(stderr, "cip_harness: error: --stall %s must be AT_S,FOR_MS, both "
                                ">= 0\n", val);
                return -1;
            }
        } else {
            fprintf(stderr, "cip_harness: error: unknown option %s\n", a);
            usage(stderr);
            return -1;
        }
        if (rc)
            return -1;
        i += takes;
    }
    return 0;
}

int main(int argc, char **argv)
{
    static cip_fw_t fw;
    static cip_board_t board;
    static const char id[] = "cip-fw-harness";
    const char *slave_path = NULL;
    struct sigaction sa;

    if (parse_args(argc, argv) != 0)
        return 2;
    memcpy(board.firmware_id, id, sizeof id - 1);
    board.firmware_version = (0u << 16) | (1u << 8) | 0u;
    board.cart_counts_per_m = opt.cart_counts_per_m;
    board.pendulum_counts_per_rev = opt.pendulum_counts_per_rev;
    board.steps_per_m = opt.steps_per_m;
    board.max_rate_millisteps_s = 400000000u; /* 400 k steps/s: 5 m/s at 80000 steps/m */
    board.max_accel_steps_s2 = 16000000u;     /* 200 m/s^2 at 80000 steps/m */
    board.min_command_timeout_us = 2000;
    board.max_command_timeout_us = 1000000;
    board.end_stop_modes = 3;
    if (cip_board_check(&board) != 0) {
        fprintf(stderr, "cip_harness: error: board description rejected (field %d)\n",
                cip_board_check(&board));
        return 2;
    }
    if (open_pty(&slave_path) != 0) {
        fprintf(stderr, "cip_harness: error: cannot open a pseudo-terminal: %s\n",
                strerror(errno));
        return 2;
    }
    if (opt.link) {
        unlink(opt.link); /* a stale link of an earlier run */
        if (symlink(slave_path, opt.link) != 0) {
            fprintf(stderr, "cip_harness: error: cannot create --link %s: %s\n", opt.link,
                    strerror(errno));
            return 2;
        }
    }
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigemptyset(&sa.sa_mask);
    sigaction(SIGINT, &sa, NULL);
    sigaction(SIGTERM, &sa, NULL);

    pendulum_init_paper(&pend, opt.theta0_rad, opt.rate0_rad_s);
    cip_framer_init(&spy_framer);
    wall_base_ns = now_ns();
    cip_fw_init(&fw, &board, opt.late_us);
    /* t_0 is the device time at boot: tick k is due at t_0 + k ms of device time */
    long long first_tick_us = (long long)(uint32_t)(fw.next_tick_us - opt.start_us);
    printf("%s\n", opt.link ? opt.link : slave_path);
    fflush(stdout);

    while (!stop_requested) {
        if (opt.duration_s >= 0.0 && elapsed_s() >= opt.duration_s)
            break;
        long long due_us = first_tick_us + (long long)fw.ticks * 1000LL;
        long long late_us = device_us() - due_us;
        if (!opt.wall_clock && late_us > SLIP_AFTER_US) {
            wall_base_ns += (late_us - SLIP_AFTER_US) * 1000LL;
            slipped_us += late_us - SLIP_AFTER_US;
        }
        cip_fw_poll(&fw);
        if (cip_fw_until_tick(&fw) <= 0)
            continue; /* a late tick: run the next one at once */
        long long deadline = wall_base_ns + (first_tick_us + (long long)fw.ticks * 1000LL) * 1000LL;
        long long wait = deadline - now_ns();
        if (wait <= 0)
            continue;
        fd_set rd, wr;
        FD_ZERO(&rd);
        FD_ZERO(&wr);
        FD_SET(master_fd, &rd);
        if (cip_fw_tx_pending(&fw))
            FD_SET(master_fd, &wr);
        struct timespec ts = {(time_t)(wait / 1000000000LL), (long)(wait % 1000000000LL)};
        int ready = pselect(master_fd + 1, &rd, &wr, NULL, &ts, NULL);
        if (ready == 0) {
            struct timespec abs_deadline = {(time_t)(deadline / 1000000000LL),
                                            (long)(deadline % 1000000000LL)};
            clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &abs_deadline, NULL);
        }
    }
    if (opt.link)
        unlink(opt.link);
    if (opt.stats) {
        fprintf(stderr,
                "cip_harness: ticks %lu late %lu frames_rx %lu host_frames %lld "
                "host_bad_frames %lld host_seq_gaps %lld host_seq_lost %lld rx_errors %u "
                "commands_dropped %u tx_frames_dropped %lu tx_discarded_bytes %lld "
                "steps_issued %lld motor_steps %lld slipped_us %lld theta %.6f x %.6f\n",
                (unsigned long)fw.ticks, (unsigned long)fw.late_ticks,
                (unsigned long)fw.frames_rx, host_frames, host_bad_frames, host_seq_gaps,
                host_seq_lost, (unsigned)fw.dev.rx_errors, (unsigned)fw.dev.commands_dropped,
                (unsigned long)fw.tx_frames_dropped, tx_discarded, steps_issued, motor_steps,
                slipped_us, pend.theta, cart_x());
    }
    close(slave_fd);
    close(master_fd);
    return 0;
}

/* simtrigger: run the mocapd trigger firmware in simavr, in real time, with its UART on a pseudo-terminal.
 *
 *   simtrigger [--edges FILE] [--camera DELAY_US:EXPOSURE_US[:low]]... [--miss CAMERA:PULSE]... trigger.elf
 *
 * Prints "PTY <path>" on stdout once the terminal is ready (and nothing else there: simavr's messages go to
 * stderr), then runs until SIGTERM or SIGINT.
 *   --edges FILE   log every level change of the trigger outputs (D9 = PB1, D10 = PB2) as "<cycle> <pin> <level>",
 *                  the simulator's cycle-accurate view of the pins (16 cycles per microsecond).
 *   --camera ...   emulate a camera on the next exposure input (A0, A1, ...): DELAY_US after each rising edge of
 *                  D9 its exposure-active signal turns on for EXPOSURE_US; ":low" makes the signal low-active.
 *                  DELAY_US + EXPOSURE_US must be shorter than the pulse period.
 *   --miss C:K     camera C does not expose on the K-th rising edge of D9 (0-based, counted from power-on).
 *
 * The UART bridge is done here, in the simulation thread (simavr's uart_pty part feeds the UART from its own
 * thread, and links /tmp/simavr-uart0, which parallel runs would share). Pacing: when the firmware sleeps, the
 * harness waits until the wall clock reaches the simulated time, so simulated time tracks real time. */
#define _GNU_SOURCE
#include <errno.h>
#include <fcntl.h>
#include <getopt.h>
#include <inttypes.h>
#include <pty.h>
#include <signal.h>
#include <stdarg.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <termios.h>
#include <time.h>
#include <unistd.h>

#include <avr_ioport.h>
#include <avr_uart.h>
#include <sim_avr.h>
#include <sim_elf.h>
#include <sim_irq.h>

#define MCU "atmega328p"
#define FREQUENCY_HZ 16000000u
#define POLL_CYCLES (FREQUENCY_HZ / 1000u)   /* look at the terminal every simulated millisecond */
#define MAX_CAMERAS 4
#define MAX_MISSES 64

static volatile sig_atomic_t stopping;

struct bridge {
    avr_t *avr;
    int master, slave;
    char path[128];
    avr_irq_t *uart_in;
    int xon;
    uint8_t in[256];
    size_t in_len, in_pos;
    uint8_t out[4096];
    size_t out_len;
    unsigned long dropped;
};

struct camera {
    avr_irq_t *pin;
    int active_low;
    avr_cycle_count_t delay_cycles, exposure_cycles;
};

struct harness {
    avr_t *avr;
    struct bridge bridge;
    FILE *edges;
    int pin_level[8];
    struct camera cameras[MAX_CAMERAS];
    int camera_count;
    struct { int camera; unsigned long pulse; } misses[MAX_MISSES];
    int miss_count;
    unsigned long rising_edges;
    struct timespec wall_start;
};

static struct harness h;

static void on_signal(int sig)
{
    (void)sig;
    stopping = 1;
}

static void log_to_stderr(avr_t *avr, const int level, const char *format, va_list ap)
{
    if (!avr || level <= avr->log)
        vfprintf(stderr, format, ap);
}

static void die(const char *what)
{
    fprintf(stderr, "simtrigger: %s: %s\n", what, strerror(errno));
    exit(1);
}

/* ---- UART <-> pseudo-terminal ---- */

static void bridge_flush(struct bridge *b)
{
    while (b->out_len) {
        const ssize_t n = write(b->master, b->out, b->out_len);
        if (n < 0) {
            if (errno == EINTR)
                continue;
            if (errno == EAGAIN && b->out_len < sizeof b->out)
                return;                         /* nobody reading yet: keep it for now */
            b->dropped += b->out_len;           /* full, or the terminal is gone: a real USB bridge drops too */
            b->out_len = 0;
            return;
        }
        memmove(b->out, b->out + n, b->out_len - (size_t)n);
        b->out_len -= (size_t)n;
    }
}

static void bridge_feed(struct bridge *b)
{
    while (b->xon && b->in_pos < b->in_len)
        avr_raise_irq(b->uart_in, b->in[b->in_pos++]);   /* may call on_xoff, which ends the loop */
}

static void on_uart_byte(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    struct bridge *b = param;
    if (b->out_len == sizeof b->out)
        bridge_flush(b);
    if (b->out_len < sizeof b->out)
        b->out[b->out_len++] = (uint8_t)value;
    else
        b->dropped++;
    if (value == '\n')
        bridge_flush(b);
}

static void on_xon(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    struct bridge *b = param;
    b->xon = 1;
    bridge_feed(b);
}

static void on_xoff(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    (void)value;
    ((struct bridge *)param)->xon = 0;
}

static avr_cycle_count_t bridge_poll(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    struct bridge *b = param;
    bridge_flush(b);
    if (b->in_pos == b->in_len) {
        const ssize_t n = read(b->master, b->in, sizeof b->in);
        b->in_pos = 0;
        b->in_len = n > 0 ? (size_t)n : 0;
    }
    bridge_feed(b);
    return when + POLL_CYCLES;
}

static void bridge_open(struct bridge *b, avr_t *avr)
{
    struct termios tio;
    b->avr = avr;
    if (openpty(&b->master, &b->slave, b->path, NULL, NULL) < 0)
        die("openpty");
    /* The harness keeps the slave open, so the master never sees a hang-up while no host is connected. */
    if (tcgetattr(b->slave, &tio) < 0)
        die("tcgetattr");
    cfmakeraw(&tio);
    if (tcsetattr(b->slave, TCSANOW, &tio) < 0)
        die("tcsetattr");
    if (fcntl(b->master, F_SETFL, fcntl(b->master, F_GETFL) | O_NONBLOCK) < 0)
        die("fcntl");

    uint32_t flags = 0;
    avr_ioctl(avr, AVR_IOCTL_UART_GET_FLAGS('0'), &flags);
    flags &= ~(uint32_t)(AVR_UART_FLAG_STDIO | AVR_UART_FLAG_POLL_SLEEP);
    avr_ioctl(avr, AVR_IOCTL_UART_SET_FLAGS('0'), &flags);

    b->uart_in = avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_INPUT);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUTPUT), on_uart_byte, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XON), on_xon, b);
    avr_irq_register_notify(avr_io_getirq(avr, AVR_IOCTL_UART_GETIRQ('0'), UART_IRQ_OUT_XOFF), on_xoff, b);
    avr_cycle_timer_register(avr, POLL_CYCLES, bridge_poll, b);
}

/* ---- trigger outputs and emulated cameras ---- */

static void camera_drive(struct camera *c, int exposing)
{
    avr_raise_irq(c->pin, exposing ? !c->active_low : c->active_low);
}

static avr_cycle_count_t camera_on(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    (void)when;
    camera_drive(param, 1);
    return 0;   /* one shot */
}

static avr_cycle_count_t camera_off(avr_t *avr, avr_cycle_count_t when, void *param)
{
    (void)avr;
    (void)when;
    camera_drive(param, 0);
    return 0;
}

static int camera_misses(int camera, unsigned long pulse)
{
    for (int i = 0; i < h.miss_count; i++)
        if (h.misses[i].camera == camera && h.misses[i].pulse == pulse)
            return 1;
    return 0;
}

static void on_output_pin(struct avr_irq_t *irq, uint32_t value, void *param)
{
    (void)irq;
    const int pin = (int)(intptr_t)param;
    const int level = (int)(value & 1u);
    if (level == h.pin_level[pin])
        return;
    h.pin_level[pin] = level;
    if (h.edges)
        fprintf(h.edges, "%" PRIu64 " %d %d\n", (uint64_t)h.avr->cycle, pin, level);
    if (pin != 1 || !level)
        return;
    for (int i = 0; i < h.camera_count; i++) {
        struct camera *c = &h.cameras[i];
        camera_drive(c, 0);   /* a push-pull output drives its idle level (simavr's pull-ups would not) */
        if (camera_misses(i, h.rising_edges))
            continue;
        avr_cycle_timer_register(h.avr, c->delay_cycles, camera_on, c);
        avr_cycle_timer_register(h.avr, c->delay_cycles + c->exposure_cycles, camera_off, c);
    }
    h.rising_edges++;
}

/* ---- real-time pacing ---- */

static void paced_sleep(avr_t *avr, avr_cycle_count_t how_long)
{
    const uint64_t cycles = avr->cycle + how_long;
    const uint64_t ns = cycles / FREQUENCY_HZ * 1000000000ull
                        + cycles % FREQUENCY_HZ * 1000000000ull / FREQUENCY_HZ;
    struct timespec target = h.wall_start;
    target.tv_sec += (time_t)(ns / 1000000000ull);
    target.tv_nsec += (long)(ns % 1000000000ull);
    if (target.tv_nsec >= 1000000000L) {
        target.tv_sec++;
        target.tv_nsec -= 1000000000L;
    }
    while (!stopping && clock_nanosleep(CLOCK_MONOTONIC, TIMER_ABSTIME, &target, NULL) == EINTR)
        ;
}

/* ---- command line ---- */

static void usage(void)
{
    fprintf(stderr, "usage: simtrigger [--edges FILE] [--camera DELAY_US:EXPOSURE_US[:low]]... "
                    "[--miss CAMERA:PULSE]... trigger.elf\n");
    exit(2);
}

static void parse_camera(const char *spec)
{
    unsigned delay_us, exposure_us;
    char polarity[8] = "";
    if (h.camera_count == MAX_CAMERAS)
        usage();
    const int n = sscanf(spec, "%u:%u:%7s", &delay_us, &exposure_us, polarity);
    if (n < 2 || (n == 3 && strcmp(polarity, "low") != 0) || exposure_us == 0)
        usage();
    struct camera *c = &h.cameras[h.camera_count++];
    c->active_low = n == 3;
    c->delay_cycles = (avr_cycle_count_t)delay_us * (FREQUENCY_HZ / 1000000u);
    c->exposure_cycles = (avr_cycle_count_t)exposure_us * (FREQUENCY_HZ / 1000000u);
    if (c->delay_cycles == 0)
        c->delay_cycles = 1;                     /* a cycle timer needs a delay */
}

static void parse_miss(const char *spec)
{
    int camera;
    unsigned long pulse;
    if (h.miss_count == MAX_MISSES || sscanf(spec, "%d:%lu", &camera, &pulse) != 2 || camera < 0)
        usage();
    h.misses[h.miss_count].camera = camera;
    h.misses[h.miss_count].pulse = pulse;
    h.miss_count++;
}

int main(int argc, char **argv)
{
    static const struct option options[] = {
        {"edges", required_argument, NULL, 'e'},
        {"camera", required_argument, NULL, 'c'},
        {"miss", required_argument, NULL, 'm'},
        {NULL, 0, NULL, 0},
    };
    const char *edges_path = NULL;
    int opt;
    while ((opt = getopt_long(argc, argv, "", options, NULL)) != -1) {
        switch (opt) {
        case 'e': edges_path = optarg; break;
        case 'c': parse_camera(optarg); break;
        case 'm': parse_miss(optarg); break;
        default: usage();
        }
    }
    if (optind != argc - 1)
        usage();

    avr_global_logger_set(log_to_stderr);
    elf_firmware_t firmware;
    memset(&firmware, 0, sizeof firmware);
    if (elf_read_firmware(argv[optind], &firmware) != 0) {
        fprintf(stderr, "simtrigger: cannot read firmware %s\n", argv[optind]);
        return 1;
    }
    strcpy(firmware.mmcu, MCU);
    firmware.frequency = FREQUENCY_HZ;
    h.avr = avr_make_mcu_by_name(firmware.mmcu);
    if (!h.avr) {
        fprintf(stderr, "simtrigger: simavr does not know %s\n", MCU);
        return 1;
    }
    avr_init(h.avr);
    avr_load_firmware(h.avr, &firmware);
    h.avr->log = LOG_ERROR;
    h.avr->sleep = paced_sleep;

    if (edges_path && !(h.edges = fopen(edges_path, "w")))
        die(edges_path);
    for (int pin = 1; pin <= 2; pin++)
        avr_irq_register_notify(avr_io_getirq(h.avr, AVR_IOCTL_IOPORT_GETIRQ('B'), pin), on_output_pin,
                                (void *)(intptr_t)pin);
    for (int i = 0; i < h.camera_count; i++) {
        struct camera *c = &h.cameras[i];
        c->pin = avr_io_getirq(h.avr, AVR_IOCTL_IOPORT_GETIRQ('C'), i);
        camera_drive(c, 0);
    }
    bridge_open(&h.bridge, h.avr);

    struct sigaction sa;
    memset(&sa, 0, sizeof sa);
    sa.sa_handler = on_signal;
    sigaction(SIGTERM, &sa, NULL);
    sigaction(SIGINT, &sa, NULL);

    printf("PTY %s\n", h.bridge.path);
    fflush(stdout);
    clock_gettime(CLOCK_MONOTONIC, &h.wall_start);

    int state = cpu_Running;
    while (!stopping && state != cpu_Done && state != cpu_Crashed)
        state = avr_run(h.avr);

    if (h.edges)
        fclose(h.edges);
    if (state == cpu_Crashed) {
        fprintf(stderr, "simtrigger: the firmware crashed at cycle %" PRIu64 "\n", (uint64_t)h.avr->cycle);
        return 1;
    }
    fprintf(stderr, "simtrigger: stopped at cycle %" PRIu64 " (%.3f s simulated), %lu bytes dropped\n",
            (uint64_t)h.avr->cycle, (double)h.avr->cycle / FREQUENCY_HZ, h.bridge.dropped);
    return 0;
}

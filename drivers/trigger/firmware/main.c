/* mocapd trigger board: command loop, pulse reports and heartbeats (docs/trigger-protocol.md).
 * Everything timing-critical happens in Timer1's hardware and ISRs (pulses.c); this loop only talks. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <avr/sleep.h>
#include <string.h>

#include "config.h"
#include "pulses.h"
#include "uart.h"
#include "wire.h"

enum error_code {                 /* the E line's codes */
    ERR_CRC = 1,                  /* the command line failed its CRC or its framing */
    ERR_UNKNOWN = 2,              /* no such command */
    ERR_SYNTAX = 3,               /* wrong number of fields or a field is not hexadecimal */
    ERR_RANGE = 4,                /* a value is out of range */
    ERR_STATE = 5,                /* not allowed in the current state */
    ERR_TOO_LONG = 6,             /* the command line overflowed the receive buffer */
};

#define CMD_MAX 48u
#define REPORT_QUEUE_MAX 16u   /* bytes already waiting to be sent, at most, when a report line is queued */

static char cmd[CMD_MAX + 1u];
static uint8_t cmd_len, cmd_overflow;
static uint8_t batch = 1;
static uint16_t heartbeat_ms = DEFAULT_HEARTBEAT_MS;
static uint64_t next_heartbeat_half;

static const char state_letters[] = {'I', 'A', 'R'};

static void reply_error(uint8_t code, const char *command)
{
    wire_begin("E");
    wire_hex(code);
    wire_space();
    wire_word(command);
    wire_end();
}

static void send_version(void)
{
    wire_begin("V");
    wire_hex(PROTOCOL_VERSION);
    wire_space();
    wire_word(FIRMWARE_ID);
    wire_hex(INPUT_COUNT);
    wire_end();
}

/* Parse exactly n hexadecimal arguments; returns 0 on success. */
static uint8_t take_args(uint32_t *args, uint8_t n)
{
    for (uint8_t i = 0; i < n; i++) {
        const char *field = wire_next();
        if (field == 0 || wire_parse_hex(field, &args[i]))
            return 1;
    }
    return wire_next() != 0;
}

static void reply_ok(const char *command, const uint32_t *values, uint8_t n)
{
    wire_begin("K ");
    wire_word(command);
    for (uint8_t i = 0; i < n; i++)
        wire_hex(values[i]);
    wire_end();
}

static void handle_command(void)
{
    if (cmd_overflow) {
        reply_error(ERR_TOO_LONG, "-");
        return;
    }
    if (wire_open(cmd, cmd_len)) {
        reply_error(ERR_CRC, "-");
        return;
    }
    const char *name = wire_next();
    if (name == 0) {
        reply_error(ERR_SYNTAX, "-");
        return;
    }
    const uint8_t state = pulses_state();
    uint32_t a[2];

    if (strcmp(name, "HELLO") == 0) {
        if (wire_next() != 0)
            reply_error(ERR_SYNTAX, name);
        else
            send_version();
    } else if (strcmp(name, "CONFIG") == 0) {
        uint32_t actual[2];
        if (take_args(a, 2))
            reply_error(ERR_SYNTAX, name);
        else if (state != STATE_IDLE)
            reply_error(ERR_STATE, name);
        else if (pulses_configure(a[0], a[1], &actual[0], &actual[1]))
            reply_error(ERR_RANGE, name);
        else
            reply_ok(name, actual, 2);
    } else if (strcmp(name, "INPUTS") == 0) {
        const uint32_t all = (1u << INPUT_COUNT) - 1u;
        if (take_args(a, 2))
            reply_error(ERR_SYNTAX, name);
        else if (state != STATE_IDLE)
            reply_error(ERR_STATE, name);
        else if ((a[0] | a[1]) & ~all)
            reply_error(ERR_RANGE, name);
        else {
            pulses_inputs((uint8_t)a[0], (uint8_t)a[1]);
            reply_ok(name, a, 2);
        }
    } else if (strcmp(name, "BATCH") == 0) {
        if (take_args(a, 1))
            reply_error(ERR_SYNTAX, name);
        else if (a[0] < 1u || a[0] > BATCH_MAX)
            reply_error(ERR_RANGE, name);
        else {
            batch = (uint8_t)a[0];
            reply_ok(name, a, 1);
        }
    } else if (strcmp(name, "HB") == 0) {
        if (take_args(a, 1))
            reply_error(ERR_SYNTAX, name);
        else if (a[0] < HEARTBEAT_MIN_MS || a[0] > HEARTBEAT_MAX_MS)
            reply_error(ERR_RANGE, name);
        else {
            heartbeat_ms = (uint16_t)a[0];
            next_heartbeat_half = clock_now_half();
            reply_ok(name, a, 1);
        }
    } else if (strcmp(name, "ARM") == 0) {
        if (take_args(a, 0))
            reply_error(ERR_SYNTAX, name);
        else if (state == STATE_RUNNING)
            reply_error(ERR_STATE, name);
        else {
            pulses_arm();
            reply_ok(name, a, 0);
        }
    } else if (strcmp(name, "START") == 0) {
        if (take_args(a, 1))
            reply_error(ERR_SYNTAX, name);
        else if (state != STATE_ARMED)
            reply_error(ERR_STATE, name);
        else {
            pulses_start(a[0]);
            reply_ok(name, a, 1);
        }
    } else if (strcmp(name, "STOP") == 0) {
        if (take_args(a, 0)) {
            reply_error(ERR_SYNTAX, name);
        } else {
            const uint64_t t_us = pulses_stop() >> 1;
            wire_begin("K ");
            wire_word(name);
            wire_hex(t_us);
            wire_end();
        }
    } else {
        reply_error(ERR_UNKNOWN, name);
    }
}

static void read_commands(void)
{
    int16_t c;
    while ((c = uart_getc()) >= 0) {
        if (c == '\r')
            continue;
        if (c == '\n') {
            cmd[cmd_len] = '\0';
            handle_command();
            cmd_len = 0;
            cmd_overflow = 0;
        } else if (cmd_len < CMD_MAX) {
            cmd[cmd_len++] = (char)c;
        } else {
            cmd_overflow = 1;
        }
    }
}

/* Send the queued pulse records: a P line for one, a B line for a run of consecutive indices. A B line's pulses
 * are one period apart, so its first pulse's time gives them all. A line is queued only when the transmit queue
 * is nearly empty, so that a report (or a heartbeat) never waits behind more than one line; what accumulates
 * meanwhile goes out in the next, longer, B line. */
static void send_reports(void)
{
    while (pulses_pending() != 0u && (pulses_pending() >= batch || pulses_run_done())
           && uart_tx_queued() <= REPORT_QUEUE_MAX) {
        struct pulse_record first, next;
        pulses_pop(&first);
        uint8_t masks[BATCH_MAX];
        uint8_t n = 1;
        masks[0] = first.exposed;
        while (n < BATCH_MAX && pulses_peek(&next) && next.index == first.index + n) {
            pulses_pop(&next);
            masks[n++] = next.exposed;
        }
        wire_begin(n == 1u ? "P" : "B");
        wire_hex(first.index);
        wire_hex(pulses_time_us(first.index));
        if (n == 1u) {
            wire_hex(first.exposed);
        } else {
            wire_hex(n);
            wire_space();
            for (uint8_t i = 0; i < n; i++)
                wire_digit(masks[i]);
        }
        wire_end();
    }
}

static void send_done(void)
{
    wire_begin("D");
    wire_hex(pulses_fired());
    wire_hex(pulses_lost());
    wire_end();
}

static void send_heartbeat(uint64_t now_half)
{
    const char state[] = {state_letters[pulses_state()], '\0'};
    wire_begin("H");
    wire_hex(now_half >> 1);
    wire_space();
    wire_word(state);
    wire_hex(pulses_fired());
    wire_hex(pulses_lost());
    wire_end();
}

int main(void)
{
    uart_init();
    pulses_init();
    sei();
    send_version();
    for (;;) {
        read_commands();
        /* A heartbeat's time is read when the transmit queue is empty, so that the host sees it after its own
         * transmission time only: the host's clock estimate uses heartbeats. Reports wait meanwhile (one line's
         * time at most; the pulse queue holds 32). */
        const uint8_t heartbeat_due = clock_now_half() >= next_heartbeat_half;
        if (heartbeat_due) {
            if (uart_tx_empty()) {
                const uint64_t now = clock_now_half();
                send_heartbeat(now);
                next_heartbeat_half = now + 2000ULL * heartbeat_ms;
            }
        } else {
            send_reports();
            if (pulses_run_done() && pulses_pending() == 0u) {
                send_done();
                pulses_finish();
            }
        }
        /* Sleep until the next interrupt (Timer1 wakes us at least once a period), unless there is work. */
        cli();
        const uint8_t work = uart_rx_ready()
                             || (heartbeat_due ? uart_tx_empty()
                                               : pulses_run_done() || pulses_pending() >= batch);
        if (!work) {
            sleep_enable();
            sei();
            sleep_cpu();
            sleep_disable();
        }
        sei();
    }
}

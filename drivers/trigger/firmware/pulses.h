/* Timer1 pulse generation, the board clock, the pulse counter and the exposure inputs.
 *
 * Timer1 runs all the time in fast PWM mode 14 (TOP = ICR1): one timer period is one pulse period. The pulses
 * are made by the compare-output hardware on OC1A/OC1B (set at BOTTOM, cleared at OCR1A/OCR1B), so their
 * period has no software jitter; software only connects the outputs (START) and disconnects them (after the
 * last pulse), always from the compare interrupt, while the output is low, so no pulse is ever cut short.
 * The board clock counts half microseconds: the overflow interrupt adds one period at each BOTTOM. */
#ifndef TRIGGER_PULSES_H
#define TRIGGER_PULSES_H

#include <stdint.h>

enum pulse_state { STATE_IDLE = 0, STATE_ARMED, STATE_RUNNING };

/* One pulse whose exposure window has closed: its index and which enabled inputs saw an exposure start. */
struct pulse_record {
    uint32_t index;
    uint8_t exposed;
};

void pulses_init(void);

/* Board time in half microseconds since reset. */
uint64_t clock_now_half(void);

/* Reprogram the period and width (only when idle); returns 0 and the achieved values in microseconds, or 1
 * when out of range. The board clock runs on across it. */
uint8_t pulses_configure(uint32_t rate_mhz, uint32_t width_us, uint32_t *period_us, uint32_t *actual_width_us);

/* Enable exposure inputs (bit i: A<i>); active_low bits mark inputs whose exposure signal is low-active. */
void pulses_inputs(uint8_t enable, uint8_t active_low);

void pulses_arm(void);                 /* counters to zero, ready to start */
void pulses_start(uint32_t count);     /* 0: until STOP */
/* End the train after at most one more pulse; returns the board time (half µs) at which the request took
 * effect: the last pulse rises after it minus a width and no later than it plus a period minus a width. */
uint64_t pulses_stop(void);

/* Take the oldest pulse record; returns 0 when there is none. */
uint8_t pulses_pop(struct pulse_record *record);
uint8_t pulses_peek(struct pulse_record *record);   /* like pulses_pop, leaving it queued */
uint8_t pulses_pending(void);
/* 1 once the run has ended: outputs disconnected and every record queued. */
uint8_t pulses_run_done(void);
void pulses_finish(void);               /* after the run's last record is sent: back to idle */
uint8_t pulses_state(void);
uint32_t pulses_fired(void);            /* pulses of the current run so far */
uint32_t pulses_lost(void);             /* records dropped because the queue was full */
/* Board time of pulse `index` of the current run, in microseconds (pulses are exactly one period apart). */
uint64_t pulses_time_us(uint32_t index);

#endif

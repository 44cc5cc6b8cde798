/* See pulses.h. Interrupt order matters: on the ATmega328P the compare-A vector outranks the overflow vector,
 * so the minimum width (WIDTH_MIN_US) guarantees that the overflow ISR, which counts a pulse at its rising
 * edge, has run before the compare ISR, which decides whether the next period carries a pulse. That holds as long
 * as nothing keeps interrupts off for that long: every ISR and atomic block here is a few dozen cycles. */
#include <avr/interrupt.h>
#include <avr/io.h>
#include <util/atomic.h>

#include "config.h"
#include "pulses.h"

#define OUTPUT_PINS (_BV(PB1) | _BV(PB2))
#define COM_BITS (_BV(COM1A1) | _BV(COM1B1))   /* non-inverting: set at BOTTOM, clear at compare match */
#define RING_SIZE 64u

struct prescaler {
    uint8_t cs;          /* clock-select bits of TCCR1B */
    uint8_t tick_half;   /* timer tick in half microseconds */
};

static const struct prescaler prescalers[] = {
    {_BV(CS11), 1u},                 /* /8: 0.5 us, periods up to 32.767 ms */
    {_BV(CS11) | _BV(CS10), 8u},     /* /64: 4 us, up to 262.14 ms */
    {_BV(CS12), 32u},                /* /256: 16 us, up to 1.04856 s */
};

/* Timer configuration, written only while idle with interrupts off. */
static uint16_t period_ticks;
static uint32_t period_half;
static uint8_t tick_half;

/* Board clock: time of the last BOTTOM handled by the overflow ISR. */
static volatile uint64_t bottom_half;

/* Run state shared with the ISRs. */
static volatile uint8_t state;
static volatile uint8_t start_request, stop_request, connected, window_open, run_done;
static volatile uint32_t limit, fired, lost;
static volatile uint64_t first_half;
static volatile uint8_t inputs_enabled, inputs_low, input_level, exposed;

static volatile struct pulse_record ring[RING_SIZE];
static volatile uint8_t ring_head, ring_tail;

static void ring_push(uint32_t index, uint8_t mask)
{
    const uint8_t next = (uint8_t)((ring_head + 1u) & (RING_SIZE - 1u));
    if (next == ring_tail) {
        lost++;
        return;
    }
    ring[ring_head].index = index;
    ring[ring_head].exposed = mask;
    ring_head = next;
}

/* Board time for a TCNT1 reading t and the overflow flag read after it (interrupts off). */
static uint64_t clock_at(uint16_t t, uint8_t overflow_pending)
{
    uint64_t now = bottom_half;
    if (overflow_pending && t < (period_ticks >> 1))
        now += period_half;                      /* wrapped, overflow ISR not run yet */
    return now + (uint32_t)t * tick_half;
}

/* Interrupts off. The board clock loses only the couple of dozen cycles from the TCNT1 reading to the restart
 * (TCNT1 is read before stopping the timer: simavr, unlike the chip, reads 0 from a stopped timer). */
static void program_timer(uint16_t ticks, uint8_t prescaler_index, uint16_t width_ticks)
{
    const uint16_t t = TCNT1;
    const uint8_t overflow_pending = TIFR1 & _BV(TOV1);
    TCCR1B = 0;
    TCNT1 = 0;
    ICR1 = (uint16_t)(ticks - 1u);
    OCR1A = (uint16_t)(width_ticks - 1u);
    OCR1B = (uint16_t)(width_ticks - 1u);
    TIFR1 = _BV(TOV1) | _BV(OCF1A) | _BV(OCF1B) | _BV(ICF1);
    TCCR1B = _BV(WGM13) | _BV(WGM12) | prescalers[prescaler_index].cs;
    bottom_half = clock_at(t, overflow_pending);
    period_ticks = ticks;
    tick_half = prescalers[prescaler_index].tick_half;
    period_half = (uint32_t)ticks * tick_half;
}

void pulses_init(void)
{
    PORTB &= (uint8_t)~(OUTPUT_PINS | _BV(PB5));
    DDRB |= OUTPUT_PINS | _BV(PB5);
    TCCR1A = _BV(WGM11);                         /* mode 14 with TCCR1B's WGM13:12; outputs disconnected */
    TIMSK1 = _BV(TOIE1) | _BV(OCIE1A);
    PCICR |= _BV(PCIE1);                         /* PORTC pin changes; PCMSK1 chooses the pins */
    uint32_t period_us, width_us;
    pulses_configure(DEFAULT_RATE_MHZ, DEFAULT_WIDTH_US, &period_us, &width_us);
}

uint64_t clock_now_half(void)
{
    uint64_t now;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        const uint16_t t = TCNT1;
        now = clock_at(t, TIFR1 & _BV(TOV1));
    }
    return now;
}

static uint32_t round_div(uint32_t n, uint32_t d)
{
    return (n + d / 2u) / d;
}

uint8_t pulses_configure(uint32_t rate_mhz, uint32_t width_us, uint32_t *period_us, uint32_t *actual_width_us)
{
    if (rate_mhz < RATE_MIN_MHZ || rate_mhz > RATE_MAX_MHZ || width_us < WIDTH_MIN_US)
        return 1;
    const uint32_t wanted_half = 2u * round_div(1000000000UL, rate_mhz);
    for (uint8_t i = 0; i < sizeof prescalers / sizeof prescalers[0]; i++) {
        const uint8_t th = prescalers[i].tick_half;
        const uint32_t ticks = round_div(wanted_half, th);
        if (ticks > 0xFFFFu)
            continue;
        const uint32_t wticks = round_div(2u * width_us, th);
        const uint32_t p_us = ticks * th / 2u, w_us = wticks * th / 2u;
        if (w_us < WIDTH_MIN_US || w_us + GAP_MIN_US > p_us)
            return 1;
        ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
            program_timer((uint16_t)ticks, i, (uint16_t)wticks);
        }
        *period_us = p_us;
        *actual_width_us = w_us;
        return 0;
    }
    return 1;
}

void pulses_inputs(uint8_t enable, uint8_t active_low)
{
    enable &= (uint8_t)((1u << INPUT_COUNT) - 1u);
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        DDRC &= (uint8_t)~enable;
        PORTC = (uint8_t)((PORTC & ~((1u << INPUT_COUNT) - 1u)) | enable);   /* pull-ups on enabled inputs */
        inputs_enabled = enable;
        inputs_low = active_low & enable;
        input_level = (uint8_t)((PINC ^ inputs_low) & enable);
        PCMSK1 = enable;
    }
}

void pulses_arm(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        fired = 0;
        lost = 0;
        limit = 0;
        run_done = 0;
        ring_head = ring_tail = 0;
        state = STATE_ARMED;
        PORTB |= _BV(PB5);
    }
}

void pulses_start(uint32_t count)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        limit = count;
        stop_request = 0;
        start_request = 1;
        state = STATE_RUNNING;
    }
}

uint64_t pulses_stop(void)
{
    uint64_t now;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        now = clock_now_half();
        if (state == STATE_RUNNING) {
            if (start_request) {                 /* not started yet: nothing to end */
                start_request = 0;
                run_done = 1;
            } else {
                stop_request = 1;
            }
        } else {
            state = STATE_IDLE;
            PORTB &= (uint8_t)~_BV(PB5);
        }
    }
    return now;
}

/* Compare match A: the falling edge of a pulse, or the same instant of an idle period. The output is low here
 * for at least GAP_MIN_US, so connecting or disconnecting the outputs cannot make or cut a pulse. */
ISR(TIMER1_COMPA_vect)
{
    if (connected) {
        if (stop_request || (limit != 0u && fired >= limit)) {
            TCCR1A &= (uint8_t)~COM_BITS;
            connected = 0;
            stop_request = 0;
            if (!window_open)
                run_done = 1;
        }
    } else if (start_request) {
        start_request = 0;
        TCCR1A |= COM_BITS;                      /* the next BOTTOM raises pulse 0 */
        connected = 1;
    }
}

/* Overflow: the timer is at TOP, BOTTOM (a rising edge when connected) follows within one tick. */
ISR(TIMER1_OVF_vect)
{
    while (TCNT1 == ICR1)                         /* with /64 and /256 a tick outlasts the ISR's entry */
        ;
    bottom_half += period_half;
    if (window_open) {                            /* the previous pulse's exposure window ends here */
        ring_push(fired - 1u, exposed);
        window_open = 0;
        if (!connected)
            run_done = 1;
    }
    if (connected) {
        if (fired == 0u)
            first_half = bottom_half;
        exposed = 0;
        if (inputs_enabled)
            window_open = 1;
        else
            ring_push(fired, 0);
        fired++;
    }
}

/* An exposure-active input changed: note which enabled inputs began an exposure. */
ISR(PCINT1_vect)
{
    const uint8_t level = (uint8_t)((PINC ^ inputs_low) & inputs_enabled);
    exposed |= (uint8_t)(level & ~input_level);
    input_level = level;
}

uint8_t pulses_peek(struct pulse_record *record)
{
    uint8_t got = 0;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        if (ring_tail != ring_head) {
            record->index = ring[ring_tail].index;
            record->exposed = ring[ring_tail].exposed;
            got = 1;
        }
    }
    return got;
}

uint8_t pulses_pop(struct pulse_record *record)
{
    const uint8_t got = pulses_peek(record);
    if (got)
        ring_tail = (uint8_t)((ring_tail + 1u) & (RING_SIZE - 1u));
    return got;
}

uint8_t pulses_pending(void)
{
    uint8_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        n = (uint8_t)((ring_head - ring_tail) & (RING_SIZE - 1u));
    }
    return n;
}

uint8_t pulses_run_done(void)
{
    return run_done;
}

void pulses_finish(void)
{
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        run_done = 0;
        state = STATE_IDLE;
        PORTB &= (uint8_t)~_BV(PB5);
    }
}

uint8_t pulses_state(void)
{
    return state;
}

uint32_t pulses_fired(void)
{
    uint32_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        n = fired;
    }
    return n;
}

uint32_t pulses_lost(void)
{
    uint32_t n;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {
        n = lost;
    }
    return n;
}

uint64_t pulses_time_us(uint32_t index)
{
    uint64_t first;
    uint32_t period;
    ATOMIC_BLOCK(ATOMIC_RESTORESTATE) {   /* only the copies: a 64-bit multiply would hold interrupts 30 µs */
        first = first_half;
        period = period_half;
    }
    return (first + (uint64_t)index * period) >> 1;
}

/* mocapd trigger board firmware: the board's constants (see docs/trigger-protocol.md, the authoritative spec).
 *
 * Target: ATmega328P at 16 MHz (Arduino Uno / Nano). Pins:
 *   D9  (PB1, OC1A)  trigger output 1  -- driven by Timer1 hardware, never by software
 *   D10 (PB2, OC1B)  trigger output 2  -- same pulse as D9, for a second group of cameras
 *   A0..A3 (PC0..PC3) exposure-active inputs from up to four cameras (internal pull-ups when enabled)
 *   D13 (PB5)        LED: lit while armed or running
 *   D0/D1            UART to the host, 115200 baud 8N1
 */
#ifndef TRIGGER_CONFIG_H
#define TRIGGER_CONFIG_H

#ifndef F_CPU
#error "F_CPU must be defined (the Makefile sets 16000000UL)"
#endif

#define PROTOCOL_VERSION 1u
#define FIRMWARE_ID "mocapd-trigger/0.1.0"
#define INPUT_COUNT 4u

#define UART_BAUD 115200UL

/* Limits of CONFIG (docs/trigger-protocol.md, "CONFIG"). */
#define RATE_MIN_MHZ 1000UL         /* 1 Hz */
#define RATE_MAX_MHZ 2000000UL      /* 2 kHz */
#define WIDTH_MIN_US 10UL           /* lets the overflow ISR count a pulse before its compare ISR runs */
#define GAP_MIN_US 50UL             /* low time left after a pulse, for the compare ISR to gate the next */

#define HEARTBEAT_MIN_MS 50u
#define HEARTBEAT_MAX_MS 10000u
#define BATCH_MAX 32u               /* pulses per B line */

/* Defaults after reset. */
#define DEFAULT_RATE_MHZ 100000UL   /* 100 Hz */
#define DEFAULT_WIDTH_US 500UL
#define DEFAULT_HEARTBEAT_MS 250u

#endif

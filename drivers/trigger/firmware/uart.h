/* Interrupt-driven UART0: a receive ring filled by the RX interrupt, a transmit ring drained by the
 * data-register-empty interrupt. Nothing here blocks an interrupt. */
#ifndef TRIGGER_UART_H
#define TRIGGER_UART_H

#include <stdint.h>

void uart_init(void);
/* Next received byte, or -1 when none is waiting. */
int16_t uart_getc(void);
/* 1 when every queued byte has gone to the UART. */
uint8_t uart_tx_empty(void);
/* Bytes waiting to be sent. */
uint8_t uart_tx_queued(void);
/* Bytes that can be queued for sending without waiting. */
uint16_t uart_tx_free(void);
/* Queue one byte, waiting (with interrupts on) while the transmit ring is full. */
void uart_putc(uint8_t c);
/* 1 when a received byte is waiting (for the idle-sleep check, called with interrupts off). */
uint8_t uart_rx_ready(void);

#endif

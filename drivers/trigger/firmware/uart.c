/* UART0 at UART_BAUD with double speed (U2X0): 115200 baud is 117647 actual at 16 MHz (+2.1 %), as on every
 * Arduino, well inside what the USB bridges (ATmega16U2, CH340, FT232) accept. */
#include <avr/interrupt.h>
#include <avr/io.h>

#include "config.h"
#include "uart.h"

#define RX_SIZE 64u   /* powers of two: the indices wrap with a mask */
#define TX_SIZE 256u

static volatile uint8_t rx_buf[RX_SIZE];
static volatile uint8_t rx_head, rx_tail;
static volatile uint8_t tx_buf[TX_SIZE];
static volatile uint8_t tx_head, tx_tail;   /* uint8_t indices wrap by themselves at 256 */

void uart_init(void)
{
    const uint16_t ubrr = (uint16_t)((F_CPU + 4UL * UART_BAUD) / (8UL * UART_BAUD) - 1UL);
    UCSR0A = _BV(U2X0);                                 /* before UBRR0: simavr takes the rate at the UBRR0L write */
    UBRR0H = (uint8_t)(ubrr >> 8);
    UBRR0L = (uint8_t)ubrr;
    UCSR0C = _BV(UCSZ01) | _BV(UCSZ00);                 /* 8N1 */
    UCSR0B = _BV(RXEN0) | _BV(TXEN0) | _BV(RXCIE0);
}

ISR(USART_RX_vect)
{
    const uint8_t framing_error = UCSR0A & _BV(FE0);
    const uint8_t c = UDR0;
    const uint8_t next = (uint8_t)((rx_head + 1u) & (RX_SIZE - 1u));
    if (next != rx_tail) {                              /* a full ring drops the byte: the line fails its CRC */
        rx_buf[rx_head] = framing_error ? 0xFFu : c;    /* 0xFF is never valid in a line */
        rx_head = next;
    }
}

ISR(USART_UDRE_vect)
{
    if (tx_head == tx_tail) {
        UCSR0B &= (uint8_t)~_BV(UDRIE0);
        return;
    }
    UDR0 = tx_buf[tx_tail];
    tx_tail++;
}

int16_t uart_getc(void)
{
    if (rx_head == rx_tail)
        return -1;
    const uint8_t c = rx_buf[rx_tail];
    rx_tail = (uint8_t)((rx_tail + 1u) & (RX_SIZE - 1u));
    return c;
}

uint8_t uart_rx_ready(void)
{
    return rx_head != rx_tail;
}

uint8_t uart_tx_empty(void)
{
    return tx_head == tx_tail;
}

uint8_t uart_tx_queued(void)
{
    return (uint8_t)(tx_head - tx_tail);
}

uint16_t uart_tx_free(void)
{
    return (uint16_t)(TX_SIZE - 1u - uart_tx_queued());
}

void uart_putc(uint8_t c)
{
    while (uart_tx_free() == 0)
        ;
    tx_buf[tx_head] = c;
    tx_head++;
    UCSR0B |= _BV(UDRIE0);
}

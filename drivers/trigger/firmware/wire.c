/* Line framing with a CRC, so that a garbled line is detected by either side and never acted upon. */
#include <util/crc16.h>

#include "uart.h"
#include "wire.h"

static uint16_t out_crc;

static void put(uint8_t c)
{
    out_crc = _crc_xmodem_update(out_crc, c);   /* poly 0x1021, MSB first: with 0xFFFF first, CCITT-FALSE */
    uart_putc(c);
}

static char hex_digit(uint8_t nibble)
{
    return (char)(nibble < 10u ? '0' + nibble : 'a' - 10 + nibble);
}

void wire_begin(const char *type)
{
    out_crc = 0xFFFFu;
    wire_word(type);
}

void wire_word(const char *word)
{
    while (*word)
        put((uint8_t)*word++);
}

void wire_space(void)
{
    put(' ');
}

void wire_digit(uint8_t nibble)
{
    put((uint8_t)hex_digit(nibble & 0x0Fu));
}

void wire_hex(uint64_t value)
{
    char digits[16];
    uint8_t n = 0;
    do {
        digits[n++] = hex_digit((uint8_t)value & 0x0Fu);
        value >>= 4;
    } while (value);
    put(' ');
    while (n)
        put((uint8_t)digits[--n]);
}

void wire_end(void)
{
    const uint16_t crc = out_crc;
    uart_putc('*');
    for (int8_t shift = 12; shift >= 0; shift -= 4)
        uart_putc((uint8_t)hex_digit((uint8_t)(crc >> shift) & 0x0Fu));
    uart_putc('\n');
}

static char *cursor;

uint8_t wire_parse_hex(const char *field, uint32_t *value)
{
    uint32_t v = 0;
    uint8_t n = 0;
    for (; *field; field++, n++) {
        const char c = *field;
        uint8_t d;
        if (c >= '0' && c <= '9')
            d = (uint8_t)(c - '0');
        else if (c >= 'a' && c <= 'f')
            d = (uint8_t)(c - 'a' + 10);
        else
            return 1;
        if (n == 8u)
            return 1;
        v = (v << 4) | d;
    }
    if (n == 0u)
        return 1;
    *value = v;
    return 0;
}

uint8_t wire_open(char *line, uint8_t len)
{
    if (len < 6u || line[len - 5u] != '*')
        return 1;
    uint32_t sent;
    if (wire_parse_hex(&line[len - 4u], &sent))
        return 1;
    uint16_t crc = 0xFFFFu;
    for (uint8_t i = 0; i < len - 5u; i++)
        crc = _crc_xmodem_update(crc, (uint8_t)line[i]);
    if (crc != (uint16_t)sent)
        return 1;
    line[len - 5u] = '\0';
    cursor = line;
    return 0;
}

char *wire_next(void)
{
    if (cursor == 0 || *cursor == '\0')
        return 0;
    char *field = cursor;
    while (*cursor && *cursor != ' ')
        cursor++;
    if (*cursor == ' ')
        *cursor++ = '\0';
    return field;
}

/* The line format of docs/trigger-protocol.md: "<payload>*<crc>\n", the payload being space-separated
 * fields, numbers in lowercase hexadecimal, and <crc> the CRC-16/CCITT-FALSE of the payload in four hex digits. */
#ifndef TRIGGER_WIRE_H
#define TRIGGER_WIRE_H

#include <stdint.h>

/* Longest line, newline included, that the board sends (a full B line is 69 bytes). */
#define WIRE_LINE_MAX 80u

/* Writing a line: wire_begin, then fields, then wire_end (which appends the CRC and the newline). */
void wire_begin(const char *type);
void wire_hex(uint64_t value);
void wire_word(const char *word);
void wire_digit(uint8_t nibble);   /* one hex digit, no separator: the masks of a B line */
void wire_space(void);
void wire_end(void);

/* Reading a line. wire_open checks the CRC of a received line (without its newline) and cuts the "*crc"
 * suffix off; it returns 0 when the line is intact. Then wire_next gives its fields in turn. */
uint8_t wire_open(char *line, uint8_t len);
char *wire_next(void);
/* Parse a field as hexadecimal (1 to 8 digits); returns 0 on success. */
uint8_t wire_parse_hex(const char *field, uint32_t *value);

#endif

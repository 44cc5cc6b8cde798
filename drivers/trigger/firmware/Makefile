# The mocapd trigger board: firmware for an ATmega328P at 16 MHz (Arduino Uno/Nano), built with Debian's
# gcc-avr and avr-libc, and the simavr harness that runs it with its UART on a pseudo-terminal.
#
#   make                          $(BUILD)/trigger.elf and $(BUILD)/trigger.hex
#   make harness                  $(BUILD)/simtrigger (needs libsimavr-dev, libelf-dev, pkg-config)
#   make flash PORT=/dev/ttyACM0  write trigger.hex with avrdude (Uno: the default 115200; old Nano: 57600)
#   make BUILD=/tmp/x ...         build somewhere else (the tests do)

BUILD ?= build
MCU := atmega328p
F_CPU := 16000000UL
PORT ?= /dev/ttyACM0
AVRDUDE_BAUD ?= 115200

AVR_CC := avr-gcc
AVR_OBJCOPY := avr-objcopy
AVR_SIZE := avr-size
AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu11 -Wall -Wextra -Werror \
              -ffunction-sections -fdata-sections
AVR_LDFLAGS := -mmcu=$(MCU) -Wl,--gc-sections

SOURCES := main.c pulses.c uart.c wire.c
HEADERS := config.h pulses.h uart.h wire.h
OBJECTS := $(SOURCES:%.c=$(BUILD)/%.o)

HOST_CC ?= cc
SIMAVR_FLAGS = $(shell pkg-config --cflags --libs simavr)

.PHONY: all harness flash clean

all: $(BUILD)/trigger.hex

$(BUILD):
	mkdir -p $@

$(BUILD)/%.o: %.c $(HEADERS) | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -c $< -o $@

$(BUILD)/trigger.elf: $(OBJECTS)
	$(AVR_CC) $(AVR_LDFLAGS) $^ -o $@
	$(AVR_SIZE) $@

$(BUILD)/trigger.hex: $(BUILD)/trigger.elf
	$(AVR_OBJCOPY) -O ihex -R .eeprom $< $@

harness: $(BUILD)/simtrigger

$(BUILD)/simtrigger: harness/simtrigger.c | $(BUILD)
	$(HOST_CC) -O2 -std=gnu11 -Wall -Wextra -Werror $< -o $@ $(SIMAVR_FLAGS)

flash: $(BUILD)/trigger.hex
	avrdude -p m328p -c arduino -P $(PORT) -b $(AVRDUDE_BAUD) -U flash:w:$<:i

clean:
	rm -rf $(BUILD)

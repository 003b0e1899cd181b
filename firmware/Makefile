# inertial-gateway firmware: two wheel-node images (left, right) and the receiver for the ATmega328P (16 MHz),
# plus host tests (protocol vectors, drivers against register-level fakes, randomised streams through the Rust
# decoder) and a simavr run of the receiver image.
#   make -C firmware all                         build/*.hex and the flash/RAM report (fails over budget)
#   make -C firmware test PYTHON=.../python      host tests + simavr test
#   make -C firmware clean
# Build-time options: make NRF_CHANNEL=90 RECEIVER_BAUD=500000 WITH_ACCEL=1 IMU_ODR_HZ=416 ... (see common/config.h)

SHELL := /bin/bash
BUILD := build
MCU := atmega328p
F_CPU := 16000000UL
PYTHON ?= $(if $(wildcard ../.venv/bin/python),$(abspath ../.venv/bin/python),python3)
VECTORS := ../tests/vectors/vectors.txt
SIM_SECONDS := 3.5

# Budget: 32 KiB flash minus the 2 KiB bootloader minus a 1 KiB margin; 2 KiB RAM minus 512 bytes for the stack.
FLASH_LIMIT := $(shell echo $$((32768 - 2048 - 1024)))
RAM_LIMIT := $(shell echo $$((2048 - 512)))

OPTIONS := NRF_CHANNEL NRF_ADDR_BASE NRF_ADDR_NODE0_LSB NRF_NODES GYRO_FS_DPS IMU_ODR_HZ WITH_ACCEL ACCEL_FS_G \
           DEBUG_BAUD RECEIVER_BAUD UART_TX_RING BATT_ADC_CHANNEL BATT_R_TOP_OHM BATT_R_BOTTOM_OHM ADC_VREF_MV
OPTION_DEFS := $(foreach o,$(OPTIONS),$(if $($(o)),-D$(o)=$($(o))))

AVR_CC := avr-gcc
AVR_CFLAGS := -mmcu=$(MCU) -DF_CPU=$(F_CPU) -Os -std=gnu99 -Wall -Wextra -Werror -Wshadow -Wstrict-prototypes \
              -ffunction-sections -fdata-sections -Icommon -Idrivers -Iavr -Iwheel_node -Ireceiver \
              $(OPTION_DEFS)
AVR_LDFLAGS := -Wl,--gc-sections

AVR_LIB := avr/clock.c avr/twi.c avr/spi.c avr/uart.c avr/adc.c avr/boot.c avr/hal_avr.c
NODE_SRC := wheel_node/main.c wheel_node/node.c drivers/imu.c drivers/nrf24.c common/protocol.c $(AVR_LIB)
RX_SRC := receiver/main.c receiver/rx.c drivers/nrf24.c common/protocol.c $(AVR_LIB)
HEADERS := $(wildcard common/*.h drivers/*.h avr/*.h wheel_node/*.h receiver/*.h)

IMAGES := $(BUILD)/wheel_node_left $(BUILD)/wheel_node_right $(BUILD)/receiver

HOST_CC := gcc
HOST_CFLAGS := -std=c99 -O1 -g -Wall -Wextra -Werror -Wshadow -fsanitize=address,undefined -fno-omit-frame-pointer \
               -fno-sanitize-recover=all -Icommon -Idrivers -Iwheel_node -Ireceiver -Itests/host
HOST_FAKES := tests/host/fake_hal.c tests/host/fake_lsm6ds33.c tests/host/fake_l3gd20h.c tests/host/fake_nrf24.c
SIM_CFLAGS := -std=gnu99 -O2 -g -Wall -Wextra -Werror -I/usr/include/simavr -Icommon -Idrivers -Itests/host -Itests/sim \
              $(OPTION_DEFS)
SIM_COMMON := tests/sim/simavr_glue.c tests/host/fake_hal.c tests/host/fake_nrf24.c drivers/nrf24.c common/protocol.c
SIM_SRC := tests/sim/sim_receiver.c $(SIM_COMMON)
SIM_NODE_SRC := tests/sim/sim_node.c tests/host/fake_lsm6ds33.c $(SIM_COMMON)
SIM_LIBS := -lsimavr

.PHONY: all size test host-test sim-test clean FORCE

all: $(addsuffix .hex,$(IMAGES)) size

# The build-time options in use; the images are rebuilt when they change.
$(BUILD)/options.txt: FORCE | $(BUILD)
	@echo '$(OPTION_DEFS)' | cmp -s - $@ || echo '$(OPTION_DEFS)' > $@

$(BUILD)/wheel_node_left.elf: $(NODE_SRC) $(HEADERS) $(BUILD)/options.txt | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -DIG_WHEEL_NODE -DNODE_ID=0 $(AVR_LDFLAGS) -o $@ $(NODE_SRC)

$(BUILD)/wheel_node_right.elf: $(NODE_SRC) $(HEADERS) $(BUILD)/options.txt | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) -DIG_WHEEL_NODE -DNODE_ID=1 $(AVR_LDFLAGS) -o $@ $(NODE_SRC)

$(BUILD)/receiver.elf: $(RX_SRC) $(HEADERS) $(BUILD)/options.txt | $(BUILD)
	$(AVR_CC) $(AVR_CFLAGS) $(AVR_LDFLAGS) -o $@ $(RX_SRC)

$(BUILD)/%.hex: $(BUILD)/%.elf
	avr-objcopy -O ihex -R .eeprom $< $@

# Flash = .text + .data (initialisers live in flash); static RAM = .data + .bss + .noinit.
size: $(addsuffix .elf,$(IMAGES))
	@status=0; printf '%-22s %8s %8s   (limits: flash %d, static RAM %d)\n' image flash ram $(FLASH_LIMIT) $(RAM_LIMIT); \
	for f in $^; do \
	  read text data bss noinit < <(avr-size -A $$f | awk '$$1==".text"{t=$$2} $$1==".data"{d=$$2} \
	      $$1==".bss"{b=$$2} $$1==".noinit"{n=$$2} END{print t+0, d+0, b+0, n+0}'); \
	  flash=$$((text + data)); ram=$$((data + bss + noinit)); \
	  printf '%-22s %8d %8d\n' $$(basename $$f .elf) $$flash $$ram; \
	  if [ $$flash -gt $(FLASH_LIMIT) ]; then echo "  $$f: flash $$flash > $(FLASH_LIMIT)"; status=1; fi; \
	  if [ $$ram -gt $(RAM_LIMIT) ]; then echo "  $$f: static RAM $$ram > $(RAM_LIMIT)"; status=1; fi; \
	done; exit $$status

$(BUILD) $(BUILD)/host $(BUILD)/sim:
	mkdir -p $@

# ---------------------------------------------------------------- host tests

$(BUILD)/host/test_vectors: tests/host/test_vectors.c common/protocol.c $(HEADERS) tests/host/testutil.h | $(BUILD)/host
	$(HOST_CC) $(HOST_CFLAGS) -o $@ tests/host/test_vectors.c common/protocol.c

$(BUILD)/host/test_drivers: tests/host/test_drivers.c $(HOST_FAKES) drivers/imu.c drivers/nrf24.c wheel_node/node.c \
		receiver/rx.c common/protocol.c $(HEADERS) $(wildcard tests/host/*.h) | $(BUILD)/host
	$(HOST_CC) $(HOST_CFLAGS) -o $@ tests/host/test_drivers.c $(HOST_FAKES) drivers/imu.c drivers/nrf24.c \
		wheel_node/node.c receiver/rx.c common/protocol.c -lm

$(BUILD)/host/gen_stream: tests/host/gen_stream.c common/protocol.c $(HEADERS) | $(BUILD)/host
	$(HOST_CC) $(HOST_CFLAGS) -o $@ tests/host/gen_stream.c common/protocol.c

host-test: $(BUILD)/host/test_vectors $(BUILD)/host/test_drivers $(BUILD)/host/gen_stream
	$(BUILD)/host/test_vectors $(VECTORS)
	$(BUILD)/host/test_drivers
	$(BUILD)/host/gen_stream 20261212 20000 $(BUILD)/host/stream.bin $(BUILD)/host/stream.txt
	$(PYTHON) tests/host/check_stream.py $(BUILD)/host/stream.bin $(BUILD)/host/stream.txt

# ---------------------------------------------------------------- simavr tests of the receiver and wheel-node images

$(BUILD)/sim/sim_receiver: $(SIM_SRC) $(HEADERS) $(wildcard tests/host/*.h tests/sim/*.h) $(BUILD)/options.txt | $(BUILD)/sim
	$(HOST_CC) $(SIM_CFLAGS) -o $@ $(SIM_SRC) $(SIM_LIBS)

$(BUILD)/sim/sim_node: $(SIM_NODE_SRC) $(HEADERS) $(wildcard tests/host/*.h tests/sim/*.h) $(BUILD)/options.txt | $(BUILD)/sim
	$(HOST_CC) $(SIM_CFLAGS) -o $@ $(SIM_NODE_SRC) $(SIM_LIBS)

sim-test: $(BUILD)/receiver.elf $(BUILD)/sim/sim_receiver $(BUILD)/wheel_node_left.elf $(BUILD)/sim/sim_node
	$(BUILD)/sim/sim_receiver $(BUILD)/receiver.elf $(BUILD)/sim $(SIM_SECONDS) 7
	$(PYTHON) tests/sim/check_sim.py $(BUILD)/sim/uart.bin $(BUILD)/sim/injected.txt $(or $(NRF_CHANNEL),76)
	$(BUILD)/sim/sim_node $(BUILD)/wheel_node_left.elf $(BUILD)/sim 3.0 673
	$(PYTHON) tests/sim/check_node.py $(BUILD)/sim/node_radio.txt $(BUILD)/sim/node_debug.txt

# The images are built (and their flash/RAM budget checked) first.
test: all host-test sim-test

clean:
	rm -rf $(BUILD)

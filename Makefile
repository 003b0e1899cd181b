# inertial-gateway: every set-up step lives here, so a fresh machine needs nothing done by hand.
#   make demo   the gateway on a simulated car through virtual serial ports, publishing over Zenoh
#   make test   every test: Rust (cargo test, clippy), Python (pytest), firmware (host tests, simavr)
#   make bench  speed and memory, ours beside the alternatives

SHELL := /bin/bash
PYTHON ?= python3
VENV := .venv
PY := $(VENV)/bin/python
DURATION ?= 60
APT_PACKAGES := gcc-avr avr-libc binutils-avr simavr libsimavr-dev
export CARGO_TERM_COLOR := never

.PHONY: all deps venv develop test test-rust test-python test-firmware lint clippy firmware demo bench fuzz clean

all: develop

# Debian packages the firmware build and simavr tests need; installed only when missing.
deps:
	@missing=""; for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || missing="$$missing $$p"; done; \
	if [ -n "$$missing" ]; then \
	  echo "installing Debian packages:$$missing"; \
	  SUDO=$$( [ "$$(id -u)" = 0 ] || echo sudo ); \
	  $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq $$missing; \
	fi

$(VENV)/.created:
	$(PYTHON) -m venv $(VENV)
	$(PY) -m pip install -q --upgrade pip
	$(PY) -m pip install -q "maturin>=1.7,<2"
	touch $@

venv: $(VENV)/.created

# Builds the Rust extension (release) into the venv and installs the package with its test extras.
develop: venv
	VIRTUAL_ENV=$(abspath $(VENV)) PATH=$(abspath $(VENV))/bin:$$PATH \
	  $(VENV)/bin/maturin develop --release --quiet --extras test

test: deps develop test-rust test-python test-firmware

test-rust:
	cargo fmt --all -- --check
	cargo test --workspace --exclude speedcore-py
	cargo clippy --workspace --all-targets -- -D warnings

test-python: develop
	$(VENV)/bin/ruff check python tests bench
	$(PY) -m mypy.stubtest inertial_gateway.speedcore
	$(PY) -m pytest -q

test-firmware: deps develop
	$(MAKE) -C firmware test PYTHON=$(abspath $(PY))

firmware: deps
	$(MAKE) -C firmware all

lint: develop
	cargo fmt --all -- --check
	cargo clippy --workspace --all-targets -- -D warnings
	$(VENV)/bin/ruff check python tests bench
	$(VENV)/bin/mypy python/inertial_gateway
	$(PY) -m mypy.stubtest inertial_gateway.speedcore

# make demo TLS=1: the daemon over mutual TLS with access control, certificates made in the demo's folder
demo: deps develop
	$(PY) -m inertial_gateway demo --duration $(DURATION) $(if $(filter 1 yes true,$(TLS)),--tls)

# the decoder's damage statistics (1M damaged frames: how often damage passes COBS + CRC-16) are a measurement,
# kept beside its property tests as an ignored test and run here
bench: develop
	cargo test --release -q -p speedcore --test decoder_props -- --ignored damage_statistics --nocapture
	$(PY) bench/run.py

fuzz:
	command -v cargo-fuzz >/dev/null || cargo install --locked cargo-fuzz
	cd crates/speedcore/fuzz && cargo +nightly fuzz run decoder -- -max_total_time=60

clean:
	cargo clean
	rm -rf $(VENV) out
	$(MAKE) -C firmware clean

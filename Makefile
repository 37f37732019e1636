# Two entry points for a fresh machine: `make demo` and `make test`.
VENV ?= .venv
PY := $(VENV)/bin/python
PIP := $(VENV)/bin/pip
STAMP := $(VENV)/.presist-installed

.PHONY: setup test demo bench clean constraints

setup: $(STAMP)

# apt: open3d needs libusb at import time. torch: timm needs torchvision, and the
# torch/torchvision pair this machine kind keeps on disk is 2.14.1/0.29.1 (PyPI's
# torchvision does not import beside the on-disk 2.13.0 CPU wheel); elsewhere take
# any pair pip resolves. The project's own requirement stays a range.
$(STAMP): pyproject.toml constraints.txt
	@if ! ldconfig -p | grep -q libusb-1.0.so.0; then \
		(apt-get install -y libusb-1.0-0 || (apt-get update && apt-get install -y libusb-1.0-0)); fi
	@avail=$$(df -Pk . | awk 'NR==2 {print $$4}'); if [ "$$avail" -lt 7340032 ]; then \
		echo "make setup: only $$((avail / 1048576)) GiB free here; the install takes about 7 GiB (torch's CUDA build alone is 5.5 GiB): free some space, or set VENV=/a/larger/disk/venv" >&2; fi
	test -x $(PY) || python3 -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	$(PIP) install -q "torch==2.14.1" "torchvision==0.29.1" || $(PIP) install -q "torch>=2.3" torchvision
	$(PIP) install -q -c constraints.txt -e ".[dev,ray]"
	touch $(STAMP)

# chromium: the report.html test renders the page in a real (headless) browser; it skips,
# saying why, when the package cannot be installed.
test: setup
	@if ! command -v chromium >/dev/null 2>&1; then \
		(apt-get install -y chromium || (apt-get update && apt-get install -y chromium)) || \
		echo "chromium could not be installed: the report.html browser test will skip"; fi
	HF_HUB_OFFLINE=1 $(PY) -m pytest -q

demo: setup
	HF_HUB_OFFLINE=1 $(VENV)/bin/presist demo --out demo_out

bench: setup
	$(PY) scripts/bench_filter.py
	$(PY) scripts/bench_ransac.py
	$(PY) scripts/bench_synth.py

# After a dependency change: pin what the venv resolved (torch's pair stays the Makefile's).
constraints: setup
	{ sed -n '/^#/p' constraints.txt; $(PIP) freeze --exclude-editable | grep -v -E '^(torch|torchvision|triton|nvidia-|cuda-)'; } > constraints.txt.new
	mv constraints.txt.new constraints.txt

clean:
	rm -rf $(VENV) demo_out

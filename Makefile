# The set-up is these targets: `make test` on a fresh clone installs everything it needs.
PYTHON ?= python3
VENV   := .venv
BIN    := $(VENV)/bin
STAMP  := $(VENV)/.installed

.PHONY: install test test-slow lint demo bench default-model images clean constraints

install: $(STAMP)

# Reinstall only when the dependency list or the pins change: a second run takes seconds.
# constraints.txt pins every package but torch to the versions the suite passed with (the
# Docker image installs with the same file); `make constraints` refreshes it.
$(STAMP): pyproject.toml constraints.txt
	test -x $(BIN)/python || $(PYTHON) -m venv $(VENV)
	$(BIN)/python -m pip install -q --upgrade pip
	$(BIN)/python -m pip install -q -c constraints.txt -e '.[all,test]'
	@# promtool (Debian's prometheus package) checks the metrics and alert rules in the tests;
	@# without it (no apt-get, no root) those tests skip and say why.
	command -v promtool >/dev/null || (apt-get update -qq && apt-get install -y -qq --no-install-recommends prometheus) || true
	@# podman builds and runs the images in the tests (tests/test_images.py, docs/deploy.md): runc
	@# (crun refuses hybrid cgroups), catatonit for `init: true`, netavark/aardvark-dns for the
	@# compose network and its service names, debootstrap for a base image without a registry.
	command -v podman >/dev/null || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq podman runc catatonit netavark aardvark-dns iptables debootstrap) || true
	@# The network test bed (loadtests/netbed.py, tests/test_network.py): namespaces and veth
	@# links (iproute2: ip, tc), loss and outages (nftables), per-host TCP settings (procps: sysctl).
	command -v nft >/dev/null && command -v tc >/dev/null && command -v sysctl >/dev/null || (apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq iproute2 nftables procps) || true
	touch $(STAMP)

constraints:
	$(BIN)/python -m pip freeze --exclude-editable | grep -v -i -E '^(torch|pact-serving)==' > constraints.txt

lint: install
	$(BIN)/ruff check .
	$(BIN)/ruff format --check .

test: lint
	$(BIN)/python -m pytest

# The long tests (about 4 min here); CI runs them after `make test` (.ci/run).
test-slow: install
	$(BIN)/python -m pytest -m slow

# The main job: the whole system (default model, backbone, heads, monitor) and one closed-loop
# simulated robot for about a minute; report in reports/demo/. Ends by itself.
demo: install
	$(BIN)/python -m clients.demo

# The checked-in model/default from nothing (docs/model.md, "The default model"): record the
# datasets (those already there are kept), train the joint run on the four offices and six
# randomized scanners, then alone on its frozen backbone a mapping head that also reads the scan
# (the same data), an odometry head that registers the scans (the offices), and the mapping head
# again on office 0 beside the randomized scanners; evaluate and publish.
# Here: ~4 min of recording, ~70 min of training (2 shared cores), 2.5 min of evaluation.
OFFICES := data/office_dart_200 data/office2_dart_70 data/office3_dart_70 data/office4_dart_70
TRAIN   := --data data/office_dart_200 $(foreach d,$(wordlist 2,4,$(OFFICES)),--add-data $(d))
# Randomized scanners, rates and speeds, each on its own floor plan (docs/sim.md has the presets).
RANDOMIZED := data/rand/hokuyo10 data/rand/hokuyo40 data/rand/rplidar55 data/rand/sick25 data/rand/sick43 \
              data/rand/sim13
RAND    := $(foreach d,$(RANDOMIZED),--add-data $(d))
RECORD  := $(BIN)/pact sim record --map procedural --workers 2
RAND_RECORD := $(RECORD) --episodes 20 --max-steps 500

data/office_dart_200:
	$(RECORD) --episodes 200 --out $@ --seed 0 --dart-noise 0.1 --waypoint-radius 3 --max-steps 800
data/office%_dart_70:
	$(RECORD) --episodes 70 --out $@ --seed $* --dart-noise 0.1 --waypoint-radius 3 --max-steps 800
data/office_200:
	$(RECORD) --episodes 200 --out $@ --seed 0
data/rand/hokuyo40:
	$(RAND_RECORD) --out $@ --seed 30 --sensor hokuyo-utm30lx --rate 40 --speed 1.5 --speed-spread 1.0
data/rand/sick25:
	$(RAND_RECORD) --out $@ --seed 31 --sensor sick-lms5xx --rate 25 --speed 1.5 --speed-spread 1.0
data/rand/rplidar55:
	$(RAND_RECORD) --out $@ --seed 32 --sensor rplidar-a1 --rate 5.5 --speed 1.0 --speed-spread 0.6
data/rand/sick43:
	$(RAND_RECORD) --out $@ --seed 33 --sensor sick-lms5xx --rate 4.3 --speed 0.5 --speed-spread 0.3
data/rand/sim13:
	$(RAND_RECORD) --out $@ --seed 34 --sensor sim --rate 13 --speed 1.5 --speed-spread 1.0
data/rand/hokuyo10:
	$(RAND_RECORD) --out $@ --seed 35 --sensor hokuyo-utm30lx --rate 10 --speed 0.8 --speed-spread 0.5

default-model: install $(OFFICES) data/office_200 $(RANDOMIZED)
	$(BIN)/pact train joint --preset small $(TRAIN) $(RAND) --sectors 36 --mapping-decoder polar \
	    --mapping-polar-bins 180 --steps 1500 --out runs/default_joint
	$(BIN)/pact train finetune --task mapping --init runs/default_joint --freeze --mapping-reads-scan $(TRAIN) $(RAND) \
	    --lr 1e-3 --steps 8000 --out runs/default_map
	$(BIN)/pact train finetune --task odometry --init runs/default_map --freeze --odometry-registers-scans $(TRAIN) \
	    --lr 1e-3 --steps 400 --out runs/default_odom
	$(BIN)/pact train finetune --task mapping --init runs/default_odom --freeze --data data/office_dart_200 \
	    $(RAND) --lr 5e-4 --steps 3000 --mapping-memory-scans 8 --out runs/default \
	    --eval --eval-data data/office_200 --deployments 50 --publish model/default

# Latency and capacity sweep over layers {3, 6, 12, 24} and robot counts, with the paper-style
# baseline; minutes. Results in reports/loadtest/ and docs/images/loadtest_sweep.png.
bench: install
	$(BIN)/python loadtests/latency.py --sweep --baseline --json reports/loadtest/sweep.json --png docs/images/loadtest_sweep.png

# The two container images, pact-train and pact-serving, with docker or podman; sizes printed.
# docker/images.sh lists its settings (ENGINE, BASE_IMAGE, CA_BUNDLE, WHEELHOUSE, TAG).
images:
	docker/images.sh

clean:
	rm -rf $(VENV) .pytest_cache .ruff_cache build *.egg-info

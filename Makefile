# Two commands on a fresh machine: `make demo` and `make test`. Both (re)build .venv.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

.PHONY: venv demo test test-all lint clean traffic-data traffic-model traffic-calibrate traffic-eval traffic-eval4 traffic-eval5 traffic-eval6 traffic-pool traffic-table \
	traffic-recalibrate traffic-eval7 traffic-eval8 traffic-eval9 traffic-pool-fresh traffic-table-fresh \
	traffic-brake-rule traffic-closed-loop traffic-decision

$(STAMP): pyproject.toml Makefile
	test -x $(PY) || $(PYTHON) -m venv $(VENV)
	$(PIP) install -q --upgrade pip
	# torch first, pinned, so nothing later pulls a multi-GB CUDA build.
	$(PIP) install -q "$(TORCH_SPEC)"
	$(PIP) install -q -e ".[test]"
	touch $(STAMP)

venv: $(STAMP)

demo: $(STAMP)
	$(VENV)/bin/risk-plugin demo --out demo_out

test: $(STAMP)
	$(PY) -m pytest -q

test-all: $(STAMP)
	$(PY) -m pytest -q -m ""

lint: $(STAMP)
	$(VENV)/bin/ruff check .

# The traffic model and its by-net table (docs/traffic.md): hours on 2 cores; every step resumes.
# RECIPE picks how the model is made: `conflict` (the default: the shipped traffic model, the
# weights of `traffic48` widened to the conflict sensor's columns and trained on 72 nets recorded
# with it) or `traffic48` (those weights: the default model before it, 48 nets from scratch;
# docs/traffic.md §3). Give each its own TRAFFIC.
RECIPE ?= conflict
TRAFFIC ?= traffic_out
RADAR_COLUMNS = radar_range_m,radar_closing_mps,cpa_time_s,cpa_miss_m,cpa_rel_speed_mps,cpa_x_m,cpa_y_m,radar_count
ROAD_COLUMNS = junction_dist_m,in_junction,link_major,link_yield,link_stop,link_red,link_foe,link_open,signal_dist_m
CONFLICT_COLUMNS = conflict_gap_s,conflict_ego_time_s,conflict_foe_time_s,conflict_ego_dist_m,conflict_foe_dist_m,conflict_foe_speed_mps,conflict_ego_yields,conflict_foe_yields,conflict_count
TRAIN_COLUMNS = speed_mps,accel_mps2,$(RADAR_COLUMNS),$(ROAD_COLUMNS)
ifeq ($(RECIPE),traffic48)
DATA_FLAGS = --factory-nets 48
TRAIN_FLAGS =
CALIBRATION_TYPES = --junction-types priority,traffic_light,right_before_left
else ifeq ($(RECIPE),conflict)
TRAFFIC48_MODEL = risk_plugin/model/traffic48_model
DATA_FLAGS = --factory-nets 72 --conflict
TRAIN_COLUMNS := $(TRAIN_COLUMNS),$(CONFLICT_COLUMNS)
TRAIN_FLAGS = --init $(TRAFFIC48_MODEL) --split-from $(TRAFFIC48_MODEL) --epochs 1 --lr 0.0005
CALIBRATION_TYPES =
else
$(error RECIPE must be conflict or traffic48, got '$(RECIPE)')
endif

traffic-data: $(STAMP)
	$(VENV)/bin/risk-plugin generate --out $(TRAFFIC)/data --seed 0 $(DATA_FLAGS) --factory-seed 0 \
	  --junction-types priority,traffic_light,right_before_left --insert-until 240 --before 6 \
	  --calm-probability 0.25 --image-size 32 --radar --road --episodes 160 --workers 2 --resume --label-truth any

# (--label-truth any: the shipped models' corpora were labelled by every contact, before the truth rule)
# a file target: once the model is written, a rerun of a later step (calibrate, eval) does not
# train again (train refuses an --out that holds a model); a killed training resumes (--resume)
traffic-model: $(TRAFFIC)/model/model.json
$(TRAFFIC)/model/model.json: | $(STAMP)
	$(MAKE) traffic-data
	$(VENV)/bin/risk-plugin train --data $(TRAFFIC)/data --out $(TRAFFIC)/model --labels online --stride 2 \
	  --config configs/traffic_model.toml --state-columns $(TRAIN_COLUMNS) --mc-samples 30 --threads 2 \
	  --seed 0 --resume --serve-mc-scope head --serve-flag-time-constant 0.7213475 $(TRAIN_FLAGS)

# p fitted to whole runs on 16 more nets (factory seeds 2 and 3: neither trained nor judged on), and
# the flag rule within 20 false flags per equipped hour and 0.5 % of calm frames flagged there
# (traffic48's calibration nets drew three junction types; the shipped model's draw all four)
CALIBRATION_EVAL = $(VENV)/bin/risk-plugin traffic-eval --model $(TRAFFIC)/model --nets 8 \
	  $(CALIBRATION_TYPES) --insert-until 240 --end 300 \
	  --equip-probability 0.4 --samples 30 --every 10
traffic-calibrate: traffic-model
	$(CALIBRATION_EVAL) --out $(TRAFFIC)/calibration_eval --factory-seed 2
	$(CALIBRATION_EVAL) --out $(TRAFFIC)/calibration_eval3 --factory-seed 3
	$(VENV)/bin/risk-plugin calibrate --model $(TRAFFIC)/model \
	  --evals $(TRAFFIC)/calibration_eval,$(TRAFFIC)/calibration_eval3 --out $(TRAFFIC)/calibrated \
	  --max-false-flags-per-hour 20 --max-calm-flagged-share 0.005 --confidence 0.9

# every held-out judgement runs the same nets' kind of traffic: only the model and the seed change
HELD_OUT_FLAGS = --nets 8 --insert-until 240 --end 300 --equip-probability 0.4 --samples 30 --every 10
HELD_OUT_EVAL = $(VENV)/bin/risk-plugin traffic-eval --model $(or $(MODEL),$(TRAFFIC)/calibrated) $(HELD_OUT_FLAGS)
# judged on 8 nets of factory seed 1 (its by-net table goes into the model card) ...
traffic-eval: $(STAMP)
	$(HELD_OUT_EVAL) --out $(TRAFFIC)/eval --factory-seed 1 --card

# ... and of factory seeds 4 and 5 (docs/traffic.md §4)
traffic-eval4: $(STAMP)
	$(HELD_OUT_EVAL) --out $(TRAFFIC)/eval4 --factory-seed 4

traffic-eval5: $(STAMP)
	$(HELD_OUT_EVAL) --out $(TRAFFIC)/eval5 --factory-seed 5

# ... and a fourth set no model was judged on before the shipped model's rule was written (factory seed 6)
traffic-eval6: $(STAMP)
	$(HELD_OUT_EVAL) --out $(TRAFFIC)/eval6 --factory-seed 6

# the three as one set of 24 nets, into the model card (runs nothing)
traffic-pool: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-pool --evals $(TRAFFIC)/eval,$(TRAFFIC)/eval4,$(TRAFFIC)/eval5 \
	  --out $(TRAFFIC)/pooled --card $(or $(MODEL),$(TRAFFIC)/calibrated)

# the held-out evaluations after the calibration, side by side (each runs on about one core), then pooled
traffic-table: traffic-calibrate
	$(MAKE) -j3 traffic-eval traffic-eval4 traffic-eval5
	$(MAKE) traffic-pool

# The operating point chosen again on 32 nets (docs/traffic.md §3, "Candidate 5 on 32 calibration nets"):
# the calibration command once more, on the calibrated model's runs of factory seeds 1, 4, 5 and 6,
# with the same bounds; then judged on three factory seeds no model has run (7, 8, 9) and pooled.
traffic-recalibrate: $(STAMP)
	$(VENV)/bin/risk-plugin calibrate --model $(TRAFFIC)/calibrated \
	  --evals $(TRAFFIC)/eval,$(TRAFFIC)/eval4,$(TRAFFIC)/eval5,$(TRAFFIC)/eval6 --out $(TRAFFIC)/recalibrated \
	  --max-false-flags-per-hour 20 --max-calm-flagged-share 0.005 --confidence 0.9

FRESH_EVAL = $(VENV)/bin/risk-plugin traffic-eval --model $(or $(MODEL),$(TRAFFIC)/recalibrated) $(HELD_OUT_FLAGS)
traffic-eval7: $(STAMP)
	$(FRESH_EVAL) --out $(TRAFFIC)/eval7 --factory-seed 7 --card

traffic-eval8: $(STAMP)
	$(FRESH_EVAL) --out $(TRAFFIC)/eval8 --factory-seed 8

traffic-eval9: $(STAMP)
	$(FRESH_EVAL) --out $(TRAFFIC)/eval9 --factory-seed 9

traffic-pool-fresh: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-pool --evals $(TRAFFIC)/eval7,$(TRAFFIC)/eval8,$(TRAFFIC)/eval9 \
	  --out $(TRAFFIC)/pooled789 --card $(or $(MODEL),$(TRAFFIC)/recalibrated)

# the whole chain: the table on seeds 1, 4, 5 and seed 6 (the first calibration's judgement), the
# second calibration on those 32 nets, and the fresh table on seeds 7, 8, 9
traffic-table-fresh:
	$(MAKE) traffic-table
	$(MAKE) traffic-eval6
	$(MAKE) traffic-recalibrate
	$(MAKE) -j3 traffic-eval7 traffic-eval8 traffic-eval9
	$(MAKE) traffic-pool-fresh

# The decision in the loop (issue 31, docs/traffic.md "Warnings and brakes"): every run equips 40 %
# of the vehicles for 240 s with the served model's MC passes and cadence.
LOOP_FLAGS = --seeds 0 --equip-probability 0.4 --end 240 --samples 30 --every 10 --model $(or $(MODEL),traffic) --no-progress
# the brake rule, from runs without reaction on 4 calibration nets (factory seed 2: no model was judged on them)
traffic-brake-rule: $(STAMP)
	$(VENV)/bin/risk-plugin factory $(TRAFFIC)/brake_nets --nets 4 --seed 2 --insert-until 240
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/brake_cal --sumocfg $(TRAFFIC)/brake_nets/*/scenario.sumocfg \
	  --variants none $(LOOP_FLAGS)
	$(VENV)/bin/risk-plugin brake-rule $(TRAFFIC)/brake_cal
# ... judged in the closed loop on 4 held-out nets of three junction types (factory seeds 13, 11, 12).
# BRAKE_RULE empty: the model's own (the shipped traffic model brakes on its flag, serving.react_on);
# BRAKE_RULE="--react-on p_q05 --react-quantile 0.05" is the rule traffic-brake-rule chose
BRAKE_RULE ?=
LOOP_NETS = $(TRAFFIC)/loop_nets13/grid-0000/scenario.sumocfg $(TRAFFIC)/loop_nets11/random-0002/scenario.sumocfg \
	$(TRAFFIC)/loop_nets11/grid-0000/scenario.sumocfg $(TRAFFIC)/loop_nets12/grid-0000/scenario.sumocfg
traffic-closed-loop: $(STAMP)
	$(VENV)/bin/risk-plugin factory $(TRAFFIC)/loop_nets13 --nets 1 --seed 13 --insert-until 240
	$(VENV)/bin/risk-plugin factory $(TRAFFIC)/loop_nets11 --nets 4 --seed 11 --insert-until 240
	$(VENV)/bin/risk-plugin factory $(TRAFFIC)/loop_nets12 --nets 1 --seed 12 --insert-until 240
	$(VENV)/bin/risk-plugin sweep --out $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop) --sumocfg $(LOOP_NETS) \
	  --variants none,dpm,ttc --react brake $(BRAKE_RULE) $(LOOP_FLAGS)
	$(VENV)/bin/risk-plugin report $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop) --truth sumo > $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop)/summary_sumo.md

# the warning on 4 more held-out nets (factory seed 12), every baseline beside the DPM
traffic-decision: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-eval --model $(or $(MODEL),traffic) --out $(TRAFFIC)/eval12 --factory-seed 12 \
	  --nets 4 --insert-until 240 --end 300 --equip-probability 0.4 --samples 30 --every 10
	$(VENV)/bin/risk-plugin contacts $(TRAFFIC)/eval12 --out $(TRAFFIC)/contacts --per-kind 6

clean:
	rm -rf $(VENV) demo_out .pytest_cache

# Two commands on a fresh machine: `make demo` and `make test`. Both (re)build .venv.
PYTHON ?= python3
VENV ?= .venv
TORCH_SPEC ?= torch==2.13.0
PY := $(VENV)/bin/python
PIP := $(PY) -m pip
STAMP := $(VENV)/.installed

# (traffic-eval-N and traffic-calibration-eval-N are pattern targets: make skips pattern rules for .PHONY)
.PHONY: venv demo test test-all lint clean traffic-data traffic-train traffic-calibrate traffic-eval traffic-pool \
	traffic-recalibrate traffic-model traffic-brake-rule traffic-closed-loop traffic-decision \
	traffic-familiarity traffic-uncertainty traffic-uncertainty-mixed traffic-closed-loop-ceiling traffic-until-clear traffic-warning traffic-ablation traffic-closed-loop-31 \
	traffic-fallback-loop traffic-domain-loop traffic-mixed-head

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

# The traffic model and its held-out table (docs/traffic.md): hours on 2 cores; every step resumes.
# `make traffic-model` rebuilds the shipped model from the repository (docs/traffic.md, "How to
# rebuild it"); each step below also runs alone. The factory seeds it spends, named once:
# - the corpus's nets, the only nets trained on;
# - the first calibration's (p fitted, the flag rule chosen on their runs);
# - the calibrated model's evaluations, which the second calibration fits on;
# - the shipped model's held-out table (no model had run them);
# - the evaluations whose by-net table goes into the judged model's card (1: the calibrated
#   model's, 7: the shipped model's).
# (The decision's nets, factory seeds 2, 11, 12 and 13, are named with its targets below.)
CORPUS_SEED = 0
CALIBRATION_SEEDS = 2,3
RECALIBRATION_SEEDS = 1,4,5,6
HELD_OUT_SEEDS = 7,8,9
CARD_SEEDS = 1,7
#
# RECIPE picks how the model is made: `conflict` (the default: the shipped traffic model, the
# weights of `traffic48` widened to the conflict sensor's columns and trained on 72 nets recorded
# with it), `traffic48` (those weights: the default model before it, 48 nets from scratch) or
# `mixed` (the shipped weights on a corpus with every road user and both careless styles;
# docs/traffic.md "The training recipe"). Give each its own TRAFFIC.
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
else ifeq ($(RECIPE),mixed)
# the shipped model's weights trained on a corpus of its own seed with every kind of road user
# and both careless styles, labelled by the truth rule, with the loss weighted to the warning's lead
# (docs/traffic.md §3 "A corpus with every road user, and a loss on the lead"); calibrated on nets of seeds no model had run
SHIPPED_MODEL = risk_plugin/model/shipped_model
CORPUS_SEED = 40
CALIBRATION_SEEDS = 41,42
LABEL_TRUTH = rule
DATA_FLAGS = --factory-nets 48 --conflict --careless-style ignore_foes,tailgate --factory-careless-share 0.3 \
	  --vehicle-mix bus:0.03,truck:0.05,motorcycle:0.04,bicycle:0.06
TRAIN_COLUMNS := $(TRAIN_COLUMNS),$(CONFLICT_COLUMNS)
TRAIN_FLAGS = --init $(SHIPPED_MODEL) --epochs 1 --lr 0.0005 --early-weight 3
CALIBRATION_TYPES =
# the calibrated model is judged on HEAD_SEEDS (a warning head fitted on those runs, cross-validated
# between them) and in the closed loop on nets of LOOP_SEED; no model had run any of them
HEAD_SEEDS = 43,44
# it brakes on its own flag (calibrate --react-on flag): p_q05 at the operating point came too late in the loop (§5)
CALIBRATION_REACT = --react-on flag
LOOP_SEED = 45
# its judged runs equipped passenger cars only (the CLI's default before a model named the classes it
# was trained on; with none given, traffic-eval and sweep now equip all five of its classes)
JUDGED_CLASSES = --equip-vclass passenger
JUDGED_MODEL = $(TRAFFIC)/calibrated
else
$(error RECIPE must be conflict, traffic48 or mixed, got '$(RECIPE)')
endif
LABEL_TRUTH ?= any
# the model the held-out evaluations judge (traffic-eval-N without MODEL)
JUDGED_MODEL ?= $(TRAFFIC)/recalibrated

comma := ,
empty :=
space := $(empty) $(empty)
seeds = $(subst $(comma),$(space),$(1))
# $(call eval_dirs,PREFIX,SEEDS): $(TRAFFIC)/PREFIX<seed> for each seed, comma-joined
eval_dirs = $(subst $(space),$(comma),$(strip $(foreach s,$(call seeds,$(2)),$(TRAFFIC)/$(1)$(s))))
# the model a seed's evaluation judges unless MODEL says: the calibrated model on the seeds the
# recalibration fits on, the recalibrated (shipped) model on every other
judged_by = $(if $(filter $(1),$(call seeds,$(RECALIBRATION_SEEDS))),$(TRAFFIC)/calibrated,$(JUDGED_MODEL))
# a missing SEED or SEEDS: one line naming the usage
EVAL_USAGE = usage: make traffic-eval SEED=N [MODEL=DIR] [CARD=1|0] (one factory seed; out: $(TRAFFIC)/evalN)
POOL_USAGE = usage: make traffic-pool SEEDS=N,M,... [MODEL=DIR] [CARD=0|DIR] (out: $(TRAFFIC)/pooledNM...)
ifneq ($(filter traffic-eval,$(MAKECMDGOALS)),)
ifneq ($(words $(call seeds,$(SEED))),1)
$(error $(EVAL_USAGE))
endif
endif
ifneq ($(filter traffic-pool,$(MAKECMDGOALS)),)
ifeq ($(strip $(SEEDS)),)
$(error $(POOL_USAGE))
endif
endif

# the corpus: 72 factory nets of CORPUS_SEED (48 for traffic48) + 160 scenario episodes
traffic-data: $(STAMP)
	$(VENV)/bin/risk-plugin generate --out $(TRAFFIC)/data --seed 0 $(DATA_FLAGS) --factory-seed $(CORPUS_SEED) \
	  --junction-types priority,traffic_light,right_before_left --insert-until 240 --before 6 \
	  --calm-probability 0.25 --image-size 32 --radar --road --episodes 160 --workers 2 --resume --label-truth $(LABEL_TRUTH)

# (--label-truth any: the shipped models' corpora were labelled by every contact, before the truth rule;
# RECIPE=mixed's by the rule)
# a file target: once the model is written, a rerun of a later step (calibrate, eval) does not
# train again (train refuses an --out that holds a model); a killed training resumes (--resume)
traffic-train: $(TRAFFIC)/model/model.json
$(TRAFFIC)/model/model.json: | $(STAMP)
	$(MAKE) traffic-data
	$(VENV)/bin/risk-plugin train --data $(TRAFFIC)/data --out $(TRAFFIC)/model --labels online --stride 2 \
	  --config configs/traffic_model.toml --state-columns $(TRAIN_COLUMNS) --mc-samples 30 --threads 2 \
	  --seed 0 --resume --serve-mc-scope head --serve-flag-time-constant 0.7213475 $(TRAIN_FLAGS)

# p fitted to whole runs on 16 more nets (CALIBRATION_SEEDS: neither trained nor judged on), and
# the flag rule within 20 false flags per equipped hour and 0.5 % of calm frames flagged there
# (traffic48's calibration nets drew three junction types; the shipped model's draw all four);
# the calibration's evaluations run side by side under -j
CALIBRATION_EVAL = $(VENV)/bin/risk-plugin traffic-eval --model $(TRAFFIC)/model --nets 8 \
	  $(CALIBRATION_TYPES) --insert-until 240 --end 300 \
	  --equip-probability 0.4 --samples 30 --every 10 $(JUDGED_CLASSES)
CALIBRATION_BOUNDS = --max-false-flags-per-hour 20 --max-calm-flagged-share 0.005 --confidence 0.9
traffic-calibration-eval-%: traffic-train
	$(CALIBRATION_EVAL) --out $(TRAFFIC)/calibration_eval$* --factory-seed $*
traffic-calibrate: $(foreach s,$(call seeds,$(CALIBRATION_SEEDS)),traffic-calibration-eval-$(s))
	$(VENV)/bin/risk-plugin calibrate --model $(TRAFFIC)/model \
	  --evals $(call eval_dirs,calibration_eval,$(CALIBRATION_SEEDS)) --out $(TRAFFIC)/calibrated \
	  $(CALIBRATION_BOUNDS) $(CALIBRATION_REACT)

# every held-out judgement runs the same nets' kind of traffic: only the model and the seed change.
# `make traffic-eval SEED=N` -> $(TRAFFIC)/evalN; several at once: `make -j3 traffic-eval-7 traffic-eval-8`.
# MODEL: the judged model (default: judged_by above); CARD=1 writes the by-net table into its card
# (the default for CARD_SEEDS), CARD=0 leaves the card alone.
HELD_OUT_FLAGS = --nets 8 --insert-until 240 --end 300 --equip-probability 0.4 --samples 30 --every 10 $(JUDGED_CLASSES)
card_flag = $(if $(filter 1,$(or $(CARD),$(if $(filter $(1),$(call seeds,$(CARD_SEEDS))),1,0))), --card)
traffic-eval: traffic-eval-$(SEED)
traffic-eval-%: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-eval --model $(or $(MODEL),$(call judged_by,$*)) $(HELD_OUT_FLAGS) --out $(TRAFFIC)/eval$* --factory-seed $*$(call card_flag,$*)

# several seeds' evaluations of one model as one set (runs nothing): `make traffic-pool SEEDS=7,8,9`
# -> $(TRAFFIC)/pooled789, into the card of the model they judged (MODEL, default: judged_by of the
# first seed; CARD=DIR another card, CARD=0 none)
POOL_CARD = $(if $(filter-out 0 1,$(CARD)),$(CARD),$(or $(MODEL),$(call judged_by,$(firstword $(call seeds,$(SEEDS))))))
traffic-pool: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-pool --evals $(call eval_dirs,eval,$(SEEDS)) \
	  --out $(TRAFFIC)/pooled$(subst $(comma),,$(SEEDS))$(if $(filter 0,$(CARD)),, --card $(POOL_CARD))

# the operating point chosen again on 32 nets (docs/traffic.md, "The training recipe"): the
# calibration command once more, on the calibrated model's runs of RECALIBRATION_SEEDS, with the
# same bounds (runs nothing; those evaluations first)
traffic-recalibrate: $(STAMP)
	$(VENV)/bin/risk-plugin calibrate --model $(TRAFFIC)/calibrated \
	  --evals $(call eval_dirs,eval,$(RECALIBRATION_SEEDS)) --out $(TRAFFIC)/recalibrated \
	  $(CALIBRATION_BOUNDS)

# The whole chain, from the repository: the corpus, the training, the first calibration (its
# evaluations of CALIBRATION_SEEDS), the calibrated model's evaluations of RECALIBRATION_SEEDS, the
# second calibration on them -> $(TRAFFIC)/recalibrated (the shipped model), then its held-out
# evaluations of HELD_OUT_SEEDS, pooled into its card. Reruns skip a written model and every
# finished net. RECIPE=traffic48 stops after the first calibration: $(TRAFFIC)/calibrated is that model.
traffic-model: traffic-calibrate
ifeq ($(RECIPE),conflict)
	$(MAKE) -j3 $(foreach s,$(call seeds,$(RECALIBRATION_SEEDS)),traffic-eval-$(s))
	$(MAKE) traffic-recalibrate
	$(MAKE) -j3 $(foreach s,$(call seeds,$(HELD_OUT_SEEDS)),traffic-eval-$(s))
	$(MAKE) traffic-pool SEEDS=$(HELD_OUT_SEEDS)
endif
ifeq ($(RECIPE),mixed)
	$(MAKE) -j2 $(foreach s,$(call seeds,$(HEAD_SEEDS)),traffic-eval-$(s))
	$(MAKE) traffic-mixed-head
	$(MAKE) traffic-closed-loop-$(LOOP_SEED) MODEL=$(TRAFFIC)/calibrated LOOP_NET_COUNT=6
endif

# RECIPE=mixed: the warning head on the calibrated model's runs of HEAD_SEEDS (runs nothing; those
# evaluations first), cross-validated between the seeds -> $(TRAFFIC)/model_warning (it did not beat the
# calibrated DPM's own flag there, so the closed loop brakes on that: docs/traffic.md §3)
traffic-mixed-head: $(STAMP)
	$(VENV)/bin/risk-plugin warning-fit --model $(TRAFFIC)/calibrated --evals $(call eval_dirs,eval,$(HEAD_SEEDS)) \
	  --sensors conflict --cv --out $(TRAFFIC)/model_warning

# The decision in the loop (issue 31, docs/traffic.md "Warnings and brakes"): every run equips 40 %
# of the vehicles for 240 s with the served model's MC passes and cadence.
# BRAKE_OR_TTC=S: the dpm variant brakes also on SUMO's TTC <= S s (run --brake-or-ttc; docs/traffic.md §5)
LOOP_FLAGS = --seeds 0 --equip-probability 0.4 --end 240 --samples 30 --every 10 --model $(or $(MODEL),traffic) --no-progress $(JUDGED_CLASSES) \
	  $(if $(BRAKE_OR_TTC),--brake-or-ttc $(BRAKE_OR_TTC))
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

# Issue 33: the traffic model's familiarity (risk.ood) and the uncertainty evaluation (docs/traffic.md §8).
# The fit: the fused features and the pictures' statistics of 8 nets of factory seed 20 (the trained junction types; no model has run them);
# judged on seed 12 (familiar: the trained types) against unfamiliar kinds of input.
# (gal_std, the Gal-scope spread, is left out since it bought nothing as a detector at 5x a prediction's cost:
# add UNC_SIGNALS="--signals gal_std --gal-samples 8" to log it again)
UNC_FLAGS = --end 200 --insert-until 180 --every 10 --samples 30 --features $(UNC_SIGNALS) --model $(or $(MODEL),traffic)
TRAINED_TYPES = priority,traffic_light,right_before_left
traffic-familiarity: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/fit20 --nets 8 --factory-seed 20 \
	  --junction-types $(TRAINED_TYPES) $(UNC_FLAGS)
	$(VENV)/bin/risk-plugin familiarity --model $(or $(MODEL),traffic) --evals $(TRAFFIC)/unc/fit20 --per-camera \
	  --out $(TRAFFIC)/model_familiar
traffic-uncertainty: traffic-familiarity
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/fam12 --nets 12 --factory-seed 12 --junction-types $(TRAINED_TYPES) $(UNC_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/allway12 --nets 4 --factory-seed 12 --junction-types allway_stop $(UNC_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/osm --nets 3 --osm sumo_nets/town.osm $(UNC_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/vclass12 --nets 4 --factory-seed 12 --junction-types $(TRAINED_TYPES) \
	  --vehicle-mix bus:0.05,truck:0.1,bicycle:0.15,motorcycle:0.05 --equip-vclass all $(UNC_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/tailgate12 --nets 4 --factory-seed 12 --junction-types $(TRAINED_TYPES) \
	  --careless-style tailgate $(UNC_FLAGS)
	for fault in dark blur drop:dash noise; do \
	  $(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/unc/$$(echo $$fault | tr -d :)12 --nets 4 --factory-seed 12 \
	    --junction-types $(TRAINED_TYPES) --image-fault $$fault $(UNC_FLAGS) || exit 1; done
	$(VENV)/bin/risk-plugin uncertainty --model $(TRAFFIC)/model_familiar --familiar $(TRAFFIC)/unc/fam12 \
	  --unfamiliar allway_stop=$(TRAFFIC)/unc/allway12,osm_town=$(TRAFFIC)/unc/osm,vehicle_classes=$(TRAFFIC)/unc/vclass12,tailgaters=$(TRAFFIC)/unc/tailgate12,dark=$(TRAFFIC)/unc/dark12,blur=$(TRAFFIC)/unc/blur12,dash_camera_dead=$(TRAFFIC)/unc/dropdash12,noise=$(TRAFFIC)/unc/noise12 \
	  --signals p_std,mode,ood,ood_fused,ood_image,ood_sensors,ood_hidden,ood_domain --card --out $(TRAFFIC)/unc/judged

# The fallback in the closed loop: three familiar nets of fam12, their cameras as rendered and all dark; braking on
# the model alone, on TTC alone, and on the model with --fallback ttc (docs/experiments/ood-pictures-2026-12-24)
FB_NETS = $(foreach n,grid-0000 junction-0011 random-0010,$(TRAFFIC)/unc/fam12/nets/$(n)/scenario.sumocfg)
FB_FLAGS = --seeds 0 --equip-probability 0.4 --end 200 --samples 30 --every 10 --no-progress --react brake
traffic-fallback-loop: $(STAMP)
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/fb_loop/s1 --sumocfg $(FB_NETS) $(FB_FLAGS) --model $(or $(MODEL),traffic) \
	  --variants none,dpm,ttc
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/fb_loop/s3_dark --sumocfg $(FB_NETS) $(FB_FLAGS) --model $(or $(MODEL),traffic) \
	  --variants dpm --image-fault dark
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/fb_loop/s2_fb --sumocfg $(FB_NETS) $(FB_FLAGS) --model $(or $(MODEL),traffic) \
	  --variants dpm --fallback ttc
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/fb_loop/s4_dark_fb --sumocfg $(FB_NETS) $(FB_FLAGS) --model $(or $(MODEL),traffic) \
	  --variants dpm --fallback ttc --image-fault dark
	$(VENV)/bin/python docs/experiments/ood-pictures-2026-12-24/closed_loop_table.py $(TRAFFIC)/fb_loop

# The fallback in the closed loop on unfamiliar nets (docs/experiments/ood-domain-2026-12-24): two nets of each of the
# all-way stop, tailgater and vehicle-mix evaluations of traffic-uncertainty, braking on the model alone, on TTC alone
# and on the model with --fallback ttc; tabled with the familiar nets of traffic-fallback-loop
DOM_KINDS = allway12 tailgate12 vclass12
traffic-domain-loop: $(STAMP)
	for k in $(DOM_KINDS); do \
	  $(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/dom_loop/$${k}_base --sumocfg $(foreach n,junction-0003 spider-0001,$(TRAFFIC)/unc/$$k/nets/$(n)/scenario.sumocfg) \
	    $(FB_FLAGS) --model $(or $(MODEL),traffic) --variants none,dpm,ttc || exit 1; \
	  $(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/dom_loop/$${k}_fb --sumocfg $(foreach n,junction-0003 spider-0001,$(TRAFFIC)/unc/$$k/nets/$(n)/scenario.sumocfg) \
	    $(FB_FLAGS) --model $(or $(MODEL),traffic) --variants dpm --fallback ttc || exit 1; done
	$(VENV)/bin/python docs/experiments/ood-domain-2026-12-24/closed_loop_table.py \
	  "all-way stops=$(TRAFFIC)/dom_loop/allway12_base,$(TRAFFIC)/dom_loop/allway12_fb" \
	  "tailgaters=$(TRAFFIC)/dom_loop/tailgate12_base,$(TRAFFIC)/dom_loop/tailgate12_fb" \
	  "other classes=$(TRAFFIC)/dom_loop/vclass12_base,$(TRAFFIC)/dom_loop/vclass12_fb" \
	  "familiar=$(TRAFFIC)/fb_loop/s1,$(TRAFFIC)/fb_loop/s2_fb"

# Issue 33 for the bundled mixed model (`make traffic-uncertainty-mixed RECIPE=mixed`; docs/traffic.md §8): its
# familiarity judged on factory seed 47 with every road user equipped and both careless styles (both trained, so its
# unfamiliar kinds are the all-way stop, the OSM town and two camera faults), then braking on it with each fallback in
# the closed loop of seed 45 (tabled against traffic-closed-loop-45's runs without reaction)
MIXED_UNC = $(TRAFFIC)/unc47
MIXED_UNC_FLAGS = --end 200 --insert-until 180 --every 10 --samples 30 --features --model $(or $(MODEL),mixed) --equip-vclass all
MIXED_UNC_DRIVERS = --careless-style ignore_foes,tailgate --vehicle-mix bus:0.03,truck:0.05,motorcycle:0.04,bicycle:0.06
traffic-uncertainty-mixed: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-eval --out $(MIXED_UNC)/fam47 --nets 6 --factory-seed 47 --junction-types $(TRAINED_TYPES) \
	  $(MIXED_UNC_DRIVERS) $(MIXED_UNC_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(MIXED_UNC)/allway47 --nets 4 --factory-seed 47 --junction-types allway_stop \
	  $(MIXED_UNC_DRIVERS) $(MIXED_UNC_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(MIXED_UNC)/osm --nets 3 --osm sumo_nets/town.osm $(MIXED_UNC_FLAGS)
	for fault in dark drop:dash; do \
	  $(VENV)/bin/risk-plugin traffic-eval --out $(MIXED_UNC)/$$(echo $$fault | tr -d :)47 --nets 3 --factory-seed 47 \
	    --junction-types $(TRAINED_TYPES) $(MIXED_UNC_DRIVERS) --image-fault $$fault $(MIXED_UNC_FLAGS) || exit 1; done
	$(VENV)/bin/risk-plugin uncertainty --model $(or $(MODEL),mixed) --familiar $(MIXED_UNC)/fam47 \
	  --unfamiliar allway_stop=$(MIXED_UNC)/allway47,osm_town=$(MIXED_UNC)/osm,dark=$(MIXED_UNC)/dark47,dash_camera_dead=$(MIXED_UNC)/dropdash47 \
	  --out $(MIXED_UNC)/judged
	for fb in ttc either; do \
	  $(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/fallback45_$$fb --sumocfg $(TRAFFIC)/loop_nets45/*/scenario.sumocfg \
	    --variants dpm --react brake --fallback $$fb $(subst --model traffic,--model $(or $(MODEL),mixed),$(LOOP_FLAGS)) || exit 1; done
	$(VENV)/bin/python docs/experiments/mixed-head-2026-12-25/closed_loop_table.py $(TRAFFIC)/closed_loop45 \
	  "the mixed flag, --fallback ttc=$(TRAFFIC)/fallback45_ttc" "the mixed flag, --fallback either=$(TRAFFIC)/fallback45_either"

# Issue 31, a brake that waits for the crossing traffic (docs/traffic.md §5 "A brake that waits for the crossing
# traffic"; after traffic-closed-loop-ceiling, on traffic_out/mixed): --brake-until-clear 1 on the calibration nets
# of seed 41 and the held-out ones of seed 45, and the perfect warning 3 s ahead with it; the tables' commands are
# in the experiment's README
traffic-until-clear: $(STAMP)
	PY=$(VENV)/bin/python bash docs/experiments/until-clear-2026-12-25/chain.sh

# Issue 31, where the closed loop's collisions go (docs/traffic.md §5 "Where the closed loop's collisions go";
# `make traffic-closed-loop-ceiling RECIPE=mixed TRAFFIC=traffic_out/mixed`, after traffic-closed-loop-45 with
# BRAKE_OR_TTC=1.25 and the flag alone into $(TRAFFIC)/flag45): the braking runs' outcomes; a perfect warning LEAD s
# ahead (oracle.py) at 1, 2, 3 and 4 s and at 2 s with --brake-hard; --brake-hard on the calibration nets of seed 41
# (the runs without reaction: traffic-closed-loop-41's) and on the held-out ones of seed 45
CEILING = docs/experiments/closed-loop-outcomes-2026-12-25
traffic-closed-loop-ceiling: $(STAMP)
	for lead in 1 2 3 4; do OMP_NUM_THREADS=1 $(VENV)/bin/python $(CEILING)/oracle.py $(TRAFFIC)/closed_loop45_or \
	  $(TRAFFIC)/oracle45_lead$$lead $$lead || exit 1; done
	OMP_NUM_THREADS=1 $(VENV)/bin/python $(CEILING)/oracle.py $(TRAFFIC)/closed_loop45_or $(TRAFFIC)/oracle45_lead2_hard 2 --brake-hard
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/hard41 --sumocfg $(TRAFFIC)/loop_nets41/*/scenario.sumocfg \
	  --variants dpm,ttc --react brake --brake-hard $(subst --model traffic,--model $(or $(MODEL),mixed),$(LOOP_FLAGS))
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/hard45 --sumocfg $(TRAFFIC)/loop_nets45/*/scenario.sumocfg \
	  --variants dpm,ttc --react brake --brake-hard $(subst --model traffic,--model $(or $(MODEL),mixed),$(LOOP_FLAGS))
	$(VENV)/bin/python $(CEILING)/tables.py $(TRAFFIC)/closed_loop45_or "the flag=$(TRAFFIC)/flag45" \
	  "the flag or TTC ≤ 1.25 s=$(TRAFFIC)/closed_loop45_or:dpm" "SUMO's TTC=$(TRAFFIC)/closed_loop45_or:ttc" \
	  "the flag, --brake-hard=$(TRAFFIC)/hard45:dpm" "SUMO's TTC, --brake-hard=$(TRAFFIC)/hard45:ttc" \
	  $(foreach l,1 2 3 4,"a perfect warning $(l) s ahead=$(TRAFFIC)/oracle45_lead$(l)") \
	  "a perfect warning 2 s ahead, --brake-hard=$(TRAFFIC)/oracle45_lead2_hard" > $(CEILING)/judged45.md
	$(VENV)/bin/risk-plugin sweep --out $(TRAFFIC)/fallback45_ttc_nbij --sumocfg $(TRAFFIC)/loop_nets45/*/scenario.sumocfg \
	  --variants dpm --react brake --fallback ttc --no-brake-in-junction $(subst --model traffic,--model $(or $(MODEL),mixed),$(LOOP_FLAGS))
	$(VENV)/bin/python $(CEILING)/tables.py $(TRAFFIC)/closed_loop45_or "the flag=$(TRAFFIC)/flag45" \
	  "--fallback ttc=$(TRAFFIC)/fallback45_ttc" "--fallback ttc, --no-brake-in-junction=$(TRAFFIC)/fallback45_ttc_nbij" >> $(CEILING)/judged45.md
	$(VENV)/bin/python $(CEILING)/tables.py $(TRAFFIC)/closed_loop41 "the flag=$(TRAFFIC)/closed_loop41:dpm" \
	  "SUMO's TTC=$(TRAFFIC)/closed_loop41:ttc" "the flag, --brake-hard=$(TRAFFIC)/hard41:dpm" \
	  "SUMO's TTC, --brake-hard=$(TRAFFIC)/hard41:ttc" > $(CEILING)/calibration41.md

# Issue 31: the warning head (risk_plugin/model/warning.py), reading the conflict sensor besides. Fitted on 52 nets:
# the uncertainty evaluations' nets (factory seeds 20 and 12) run again as served now (each vehicle's own prediction
# phase; their logs carry the sensor columns), cross-validated there (--cv; and without the sensor, cv_none); judged
# on 12 nets of factory seed 32 that no model had run (all four junction types), and the head before on 12 nets of
# seed 30. The ablation of the inputs on 4 nets of seed 30; the closed loop on 6 nets of seed 31 and 8 of seed 33.
WARN_FLAGS = --insert-until 240 --end 300 --equip-probability 0.4 --samples 30 --every 10 --model $(or $(MODEL),traffic)
WARN_FIT_FLAGS = --end 200 --insert-until 180 --every 10 --samples 30 --model $(or $(MODEL),traffic)
WARN_FIT = $(TRAFFIC)/warn/fit
WARN_CV_EVALS = $(WARN_FIT)/fit20,$(WARN_FIT)/fam12,$(WARN_FIT)/allway12,$(WARN_FIT)/tailgate12,$(WARN_FIT)/vclass12
traffic-warning: $(STAMP)
	$(VENV)/bin/risk-plugin traffic-eval --out $(WARN_FIT)/fit20 --nets 16 --factory-seed 20 --junction-types $(TRAINED_TYPES) $(WARN_FIT_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(WARN_FIT)/fam12 --nets 12 --factory-seed 12 --junction-types $(TRAINED_TYPES) $(WARN_FIT_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(WARN_FIT)/allway12 --nets 8 --factory-seed 12 --junction-types allway_stop $(WARN_FIT_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(WARN_FIT)/tailgate12 --nets 8 --factory-seed 12 --junction-types $(TRAINED_TYPES) \
	  --careless-style tailgate $(WARN_FIT_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(WARN_FIT)/vclass12 --nets 8 --factory-seed 12 --junction-types $(TRAINED_TYPES) \
	  --vehicle-mix bus:0.05,truck:0.1,bicycle:0.15,motorcycle:0.05 --equip-vclass all $(WARN_FIT_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/warn/held30 --nets 12 --factory-seed 30 $(WARN_FLAGS)
	$(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/warn/held32 --nets 12 --factory-seed 32 $(WARN_FLAGS)
	$(VENV)/bin/risk-plugin warning-fit --model $(or $(MODEL),traffic) --evals $(WARN_CV_EVALS) --sensors conflict --cv \
	  --judge $(TRAFFIC)/warn/held32 --out $(TRAFFIC)/model_warning
	$(VENV)/bin/risk-plugin warning-fit --model $(or $(MODEL),traffic) --evals $(WARN_CV_EVALS) --cv \
	  --judge $(TRAFFIC)/warn/held32 --out $(TRAFFIC)/warn/cv_none
ABLATIONS = none cameras conflict radar road ego
traffic-ablation: $(STAMP)
	for a in $(ABLATIONS); do \
	  $(VENV)/bin/risk-plugin traffic-eval --out $(TRAFFIC)/ablation/$$a --factory-seed 30 --nets 4 --insert-until 180 \
	    --end 200 --equip-probability 0.4 --samples 30 --every 10 --model $(or $(MODEL),traffic) \
	    $$([ $$a = none ] || echo --ablate $$a) || exit 1; done
	$(VENV)/bin/risk-plugin ablation $(foreach a,$(ABLATIONS),$(TRAFFIC)/ablation/$(a)) --out $(TRAFFIC)/ablation/table
LOOP31 = $(foreach n,grid-0000 spider-0001 random-0002 junction-0003 random-0010 spider-0009,$(TRAFFIC)/loop_nets31/$(n)/scenario.sumocfg)
# BRAKE_MODEL: the model whose flag the dpm variant brakes on (default: the shipped one; $(TRAFFIC)/model_warning: the head's)
traffic-closed-loop-31: $(STAMP)
	$(VENV)/bin/risk-plugin factory $(TRAFFIC)/loop_nets31 --nets 12 --seed 31 --insert-until 240
	$(VENV)/bin/risk-plugin sweep --out $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop31) --sumocfg $(LOOP31) \
	  --variants none,dpm,ttc --react brake $(subst --model $(or $(MODEL),traffic),--model $(or $(BRAKE_MODEL),$(MODEL),traffic),$(LOOP_FLAGS))
	$(VENV)/bin/risk-plugin report $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop31) --truth sumo > $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop31)/summary_sumo.md
# the same on the first LOOP_NET_COUNT nets (default 8) of a factory seed: `make traffic-closed-loop-33` (all 8 nets of
# seed 33; no model had run them; every junction type) -> $(TRAFFIC)/closed_loop33
LOOP_NET_COUNT ?= 8
traffic-closed-loop-%: $(STAMP)
	$(VENV)/bin/risk-plugin factory $(TRAFFIC)/loop_nets$* --nets $(LOOP_NET_COUNT) --seed $* --insert-until 240
	$(VENV)/bin/risk-plugin sweep --out $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop$*) --sumocfg $(TRAFFIC)/loop_nets$*/*/scenario.sumocfg \
	  --variants none,dpm,ttc --react brake $(subst --model $(or $(MODEL),traffic),--model $(or $(BRAKE_MODEL),$(MODEL),traffic),$(LOOP_FLAGS))
	$(VENV)/bin/risk-plugin report $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop$*) --truth sumo > $(or $(LOOP_OUT),$(TRAFFIC)/closed_loop$*)/summary_sumo.md

clean:
	rm -rf $(VENV) demo_out .pytest_cache

# Two commands do everything on a fresh Debian 12 / Python 3.11 machine:
#   make demo   set up, then run the main job on the embedded sample
#   make test   set up, then run ruff and the test suite
PYTHON ?= python3
VENV   ?= .venv
PY     := $(VENV)/bin/python
# Reinstall when the dependency pins change.
STAMP  := $(VENV)/.installed-$(shell cat setup.py | sha1sum | cut -c1-12)
DEMO_OUT ?= out/demo

.PHONY: setup system-deps demo test lint bench samples default-checkpoint ablation many-task motion gate-target object-motion object-code shift-predictor reward-coverage reward-branches clean

# Offscreen OpenGL for MuJoCo (rodyn sim): EGL on Mesa, OSMesa as the alternative backend.
APT_PACKAGES := libegl1 libegl-mesa0 libgl1-mesa-dri libosmesa6

setup: system-deps $(STAMP)

# A failed install only warns: the rendering tests then skip outside CI, and under CI=true (which pytest
# sees too) they fail instead, so a machine that cannot render still turns CI red -- but one that renders
# with what it has (e.g. EGL present, only OSMesa missing) does not fail on an apt-get it did not need.
system-deps:
	@missing=$$(for p in $(APT_PACKAGES); do dpkg -s $$p >/dev/null 2>&1 || echo $$p; done); \
	fail() { echo "warning: $$1: simulator rendering tests will skip (and fail under CI=true)"; }; \
	if [ -n "$$missing" ]; then \
	  if [ "$$(id -u)" = 0 ]; then SUDO=; elif command -v sudo >/dev/null; then SUDO=sudo; else SUDO=none; fi; \
	  if [ "$$SUDO" = none ]; then \
	    fail "cannot apt-get install $$(echo $$missing) (not root)"; \
	  else \
	    echo "installing system packages:" $$missing; \
	    { $$SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $$SUDO apt-get install -y -qq \
	      --no-install-recommends $$missing >/dev/null; } \
	      || fail "apt-get failed for $$(echo $$missing)"; \
	  fi; \
	fi

$(STAMP): setup.py
	@test -x $(PY) || $(PYTHON) -m venv $(VENV)
	# torch first and exactly pinned: it resolves to the CPU build on local disk, not a multi-GB CUDA build.
	$(PY) -m pip install --quiet torch==2.13.0
	$(PY) -m pip install --quiet -e '.[ros,sim,test,gym]'
	@rm -f $(VENV)/.installed-*
	@touch $@

test: setup
	$(PY) -m ruff check .
	$(PY) -m pytest

lint: setup
	$(PY) -m ruff check .

demo: setup
	$(PY) -m rodyn_ros.demo --out $(DEMO_OUT)

bench: setup
	$(PY) bench/bag2dataset.py
	$(PY) bench/sim.py
	$(PY) bench/tokenizer.py
	$(PY) bench/rollout.py --checkpoint models/default/world_model
	$(PY) bench/node_soak.py --seconds 180

# The recipe of models/default (CPU, every step resumes where it stopped: about two hours on 2 cores to the 46-task
# model, then several hours more for the motion and object-layer recipes after it).
R := $(VENV)/bin/rodyn
DATA := out/data/sim.zarr
default-checkpoint: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	# two phases (resumed in the same run folder): 1100 steps on 4-frame windows, then to 2000 on 8-frame
	# windows (the evaluation horizon), batch 8 to keep the step cost; see docs/model.md "Scene fidelity"
	$(R) train-tokenizer --data $(DATA) --out out/runs/tok_rd --steps 1100
	$(R) train-tokenizer --data $(DATA) --out out/runs/tok_rd --steps 2000 --batch-size 8 --set train.future_frames=8
	$(R) train-mask --data $(DATA) --out out/runs/mask/mask_net --steps 1000
	$(R) train-ar --data $(DATA) --tokenizer out/runs/tok_rd/tokenizer --out out/runs/ar_full --steps 1200
	# then 400 fine-tuning steps that add the parallel-decoding query stream (docs/model.md "Parallel decoding")
	$(R) train-ar --data $(DATA) --tokenizer out/runs/tok_rd/tokenizer --init out/runs/ar_full/world_model \
	  --out out/runs/ar_par --steps 400 --set model.parallel_decoding=true --set train.lr=4.0e-4
	# then the many-task fine-tune (46 tasks, object-weighted tokenizer loss) from those fp32 run folders: the
	# default from a7084d8 (2026-12-15) (docs/model.md "Many tasks")
	$(MAKE) many-task MT=out/runs/many_task MT_TOK_INIT=out/runs/tok_rd/tokenizer MT_AR_INIT=out/runs/ar_par/world_model
	$(R) export out/runs/many_task/ar/world_model models/default/world_model --half --force
	# then the motion-path fine-tune of that model (docs/model.md "Objects that move"): the default from 2026-12-22
	$(MAKE) motion
	$(R) export out/motion/ar_motion/world_model models/default/world_model --half --force
	# then the object layer with its coded shift and the shift predictor, on that model's transformer retrained on
	# three times the layouts for 600 steps, the predictor trained on them too (docs/model.md "A shift predictor"),
	# with the scene behind the arm in its blend (a decode-time switch, no weights: docs/model.md "The place the
	# arm left"): the default since 2026-12-25
	$(MAKE) shift-predictor
	$(R) export $(OM)/ar_more3_600/world_model models/default/world_model --half --force \
	  --shift-predictor $(OM)/ar_shift_step3/world_model --scene-plate on
	$(R) export out/runs/mask/mask_net models/default/mask_net --force
	$(R) evaluate --checkpoint models/default/world_model --data $(DATA) --split val --samples 4 \
	  --max-windows 40 --passes 1 --out out/eval_default
	# where the policy looks: the validation episodes imagined whole, as DP3 clouds (docs/model.md)
	$(R) eval-clouds --checkpoint models/default/world_model --data $(DATA) --split val --slide imagined \
	  --out out/clouds_default

# The paper's ablation rows on the default data at one reduced, identical budget per row (ABL_TOK_STEPS tokenizer
# steps, ABL_AR_STEPS world-model steps; "+ mask-guided AR" is the full recipe here: the perceptual loss that
# separates "full" needs VGG weights this machine cannot download). Every step resumes; docs/model.md "Ablations".
ABL := out/ablation
ABL_TOK_STEPS ?= 400
ABL_AR_STEPS ?= 400
ablation: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	$(R) train-tokenizer --data $(DATA) --out $(ABL)/tok_2d --steps $(ABL_TOK_STEPS) --set 'model.modalities=[rgb]'
	$(R) train-tokenizer --data $(DATA) --out $(ABL)/tok_naive --steps $(ABL_TOK_STEPS) --set model.fusion=naive_concat
	$(R) train-tokenizer --data $(DATA) --out $(ABL)/tok_rd --steps $(ABL_TOK_STEPS)
	$(R) train-ar --data $(DATA) --tokenizer $(ABL)/tok_2d/tokenizer --out $(ABL)/ar_2d --steps $(ABL_AR_STEPS) \
	  --set model.mask_guidance=false
	$(R) train-ar --data $(DATA) --tokenizer $(ABL)/tok_naive/tokenizer --out $(ABL)/ar_naive --steps $(ABL_AR_STEPS) \
	  --set model.mask_guidance=false
	$(R) train-ar --data $(DATA) --tokenizer $(ABL)/tok_rd/tokenizer --out $(ABL)/ar_rd --steps $(ABL_AR_STEPS) \
	  --set model.mask_guidance=false
	$(R) train-ar --data $(DATA) --tokenizer $(ABL)/tok_rd/tokenizer --out $(ABL)/ar_full --steps $(ABL_AR_STEPS)
	$(R) evaluate --checkpoint $(ABL)/ar_full/world_model --ablation "2D baseline=$(ABL)/ar_2d/world_model" \
	  --ablation "naive concat=$(ABL)/ar_naive/world_model" --ablation "+ RD tokenizer=$(ABL)/ar_rd/world_model" \
	  --data $(DATA) --split val --samples 4 --max-windows 40 --no-rewards --out $(ABL)/eval

# Many tasks (issue 10 item 5): fine-tune a world model on the 46 training tasks (family:train), evaluate on
# the held-out family (family:heldout, never trained on) and on the default data's validation layouts. Starts
# from MT_TOK_INIT / MT_AR_INIT: by default the shipped model (itself this recipe's output since a7084d8 (2026-12-15), so
# this fine-tunes it further); make default-checkpoint passes its 4-task fp32 run folders instead
# (MT_TOK_INIT=out/runs/tok_rd/tokenizer MT_AR_INIT=out/runs/ar_par/world_model), as the measured run did.
# About an hour on 2 cores; every step resumes.
MT := out/many_task
MT_TOK_INIT ?= models/default/world_model
MT_AR_INIT ?= models/default/world_model
many-task: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	$(R) sim --tasks family:train --episodes 6 --val-episodes 1 --seed 11 --out out/data/train46.zarr
	$(R) sim --tasks family:heldout --episodes 0 --val-episodes 10 --seed 7 --out out/data/heldout.zarr
	$(R) train-tokenizer --data out/data/train46.zarr --init $(MT_TOK_INIT) --out $(MT)/tok --steps 600 \
	  --batch-size 8 --set train.future_frames=8 --set train.lr=2.0e-4 --set train.warmup_steps=50 \
	  --set train.val_every=200 --set train.ckpt_every=100 --set loss.object_weight=10
	$(R) train-ar --data out/data/train46.zarr --tokenizer $(MT)/tok/tokenizer --init $(MT_AR_INIT) --out $(MT)/ar \
	  --steps 600 --set train.lr=4.0e-4 --set train.ckpt_every=100 --set train.val_every=200
	$(R) export $(MT)/ar/world_model $(MT)/world_model --half --force
	$(R) evaluate --checkpoint $(MT)/world_model --data out/data/heldout.zarr --split all --samples 4 \
	  --max-windows 40 --no-rewards --out $(MT)/eval_heldout
	$(R) evaluate --checkpoint $(MT)/world_model --data $(DATA) --split val --samples 4 --max-windows 40 \
	  --no-rewards --out $(MT)/eval_val

# Objects that move (docs/model.md "Objects that move"): the shipped default's dynamics pair fine-tuned with the
# motion path (model.motion: a displacement field moves the reference frame before the gate), and beside it the
# same fine-tune without it, at one identical budget; then each one's world model, and one table of both on
# held-out layouts (the four default tasks and the held-out family), the long-horizon curve and the clouds.
# The context pair stays frozen (its tokens are the default's). Every step resumes. The measured run started from
# the 46-task default; the shipped default is now this recipe's output, so rerunning it fine-tunes that further.
MO := out/motion
MO_TOK_STEPS ?= 160
MO_AR_STEPS ?= 300
MO_TOK := --data $(DATA),out/data/train46.zarr --init models/default/world_model --steps $(MO_TOK_STEPS) \
  --batch-size 8 --set train.future_frames=8 --set train.lr=2.0e-4 --set train.warmup_steps=20 \
  --set train.val_every=100 --set train.ckpt_every=25 --set train.freeze_context=true --set loss.object_weight=10
MO_AR := --data out/data/train46.zarr --init models/default/world_model --steps $(MO_AR_STEPS) --set train.lr=4.0e-4 \
  --set train.warmup_steps=20 --set train.ckpt_every=50 --set train.val_every=100 --set train.window_stride=2
MO_EVAL := --split all --samples 4 --max-windows 40 --no-rewards
motion: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	$(R) sim --tasks family:train --episodes 6 --val-episodes 1 --seed 11 --out out/data/train46.zarr
	$(R) sim --tasks family:heldout --episodes 0 --val-episodes 10 --seed 7 --out out/data/heldout.zarr
	$(R) sim --config config/sim_long.yaml --episodes 0 --val-episodes 5 --seed 1 --out out/data/long.zarr
	$(R) sim --config config/sim_long.yaml --tasks family:heldout --episodes 0 --val-episodes 5 --seed 7 \
	  --out out/data/long_heldout.zarr
	$(R) train-tokenizer $(MO_TOK) --out $(MO)/tok_motion --set model.motion=true --set model.motion_gate=true \
	  --set loss.warp=0.5 --set loss.flow_object=0.1
	$(R) train-tokenizer $(MO_TOK) --out $(MO)/tok_blend
	$(R) train-ar $(MO_AR) --tokenizer $(MO)/tok_motion/tokenizer --out $(MO)/ar_motion
	$(R) train-ar $(MO_AR) --tokenizer $(MO)/tok_blend/tokenizer --out $(MO)/ar_blend
	$(R) export $(MO)/ar_motion/world_model $(MO)/motion --half --force
	$(R) export $(MO)/ar_blend/world_model $(MO)/blend --half --force
	$(R) evaluate --checkpoint $(MO)/motion --ablation "blend (control)=$(MO)/blend" \
	  --ablation "shipped default=models/default/world_model" --data $(DATA) $(MO_EVAL) --split val --out $(MO)/eval_val
	$(R) evaluate --checkpoint $(MO)/motion --ablation "blend (control)=$(MO)/blend" \
	  --ablation "shipped default=models/default/world_model" --data out/data/heldout.zarr $(MO_EVAL) \
	  --out $(MO)/eval_heldout
	$(R) evaluate --checkpoint $(MO)/motion --data out/data/long.zarr --horizon 64 --no-action-following --slide imagined \
	  $(MO_EVAL) --out $(MO)/eval_long
	$(R) evaluate --checkpoint $(MO)/motion --data out/data/long_heldout.zarr --horizon 64 --no-action-following --slide imagined \
	  $(MO_EVAL) --out $(MO)/eval_long_heldout
	$(R) eval-clouds --checkpoint $(MO)/motion --data $(DATA) --split val --out $(MO)/clouds

# The motion gate's own target (docs/model.md "The gate target, measured"): the shipped default's dynamics pair
# fine-tuned with loss.gate_target for 160 and for 800 steps, its control (160 steps without the target); then,
# at 800 steps from the default each, the control without the target and the target with loss.gate_keep_exact;
# a world model on each gate-target tokenizer and the 800-step control, all beside the shipped default on
# held-out layouts. Every step resumes. GT_LONG_STEPS is the longer runs' total.
GT := out/gate
GT_LONG_STEPS ?= 800
GT_TOK := $(MO_TOK) --set model.motion=true --set model.motion_gate=true --set loss.warp=0.5 --set loss.flow_object=0.1
gate-target: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	$(R) sim --tasks family:train --episodes 6 --val-episodes 1 --seed 11 --out out/data/train46.zarr
	$(R) sim --tasks family:heldout --episodes 0 --val-episodes 10 --seed 7 --out out/data/heldout.zarr
	$(R) train-tokenizer $(GT_TOK) --out $(GT)/tok_control
	$(R) train-tokenizer $(GT_TOK) --out $(GT)/tok_gate --set loss.gate_target=1.0
	# the long run continues the 160-step one (as measured: its first 160 steps on the 160-step schedule)
	test -d $(GT)/tok_gate_long || cp -r $(GT)/tok_gate $(GT)/tok_gate_long
	$(R) train-tokenizer $(GT_TOK) --out $(GT)/tok_gate_long --set loss.gate_target=1.0 --steps $(GT_LONG_STEPS)
	$(R) train-tokenizer $(GT_TOK) --out $(GT)/tok_control_long --steps $(GT_LONG_STEPS)
	$(R) train-tokenizer $(GT_TOK) --out $(GT)/tok_exact_long --steps $(GT_LONG_STEPS) --set loss.gate_target=1.0 \
	  --set loss.gate_keep_exact=true
	for t in tok_control tok_gate tok_gate_long tok_control_long tok_exact_long; do \
	  $(R) eval-tokenizer --checkpoint $(GT)/$$t/tokenizer --data $(DATA) --split val --future-frames 8 --max-batches 5 \
	    --out $(GT)/$$t/eval_val.json && \
	  $(R) eval-tokenizer --checkpoint $(GT)/$$t/tokenizer --data out/data/heldout.zarr --split all --future-frames 8 \
	    --max-batches 5 --out $(GT)/$$t/eval_heldout.json || exit 1; done
	for t in gate gate_long control_long exact_long; do \
	  $(R) train-ar $(MO_AR) --tokenizer $(GT)/tok_$$t/tokenizer --out $(GT)/ar_$$t && \
	  $(R) export $(GT)/ar_$$t/world_model $(GT)/$$t --half --force && \
	  $(R) evaluate --checkpoint $(GT)/$$t --ablation "shipped default=models/default/world_model" --data $(DATA) \
	    $(MO_EVAL) --split val --out $(GT)/$$t/eval_val && \
	  $(R) evaluate --checkpoint $(GT)/$$t --ablation "shipped default=models/default/world_model" \
	    --data out/data/heldout.zarr $(MO_EVAL) --out $(GT)/$$t/eval_heldout || exit 1; done

# A per-object displacement (docs/model.md "A warp per object"): first what moving the reference could gain at
# all (rodyn motion-oracle: copy, the mask centroid's shift, the best single shift), then the shipped default's
# dynamics pair fine-tuned with model.object_motion (an object layer segmented from the reference, moved rigidly by
# one shift per frame) and, at the identical budget, the same fine-tune without it; the object layer's tokenizer
# also with shifts under 1 px as none and with the masks' exact shift; each one's world model; one table of them
# beside the shipped default on held-out layouts. Every step resumes (about 2 hours on 2 cores).
OM := out/object_motion
OM_TOK_STEPS ?= 400
OM_TOK := $(MO_TOK) --steps $(OM_TOK_STEPS) --set model.motion=true --set model.motion_gate=true \
  --set loss.warp=0.5 --set loss.flow_object=0.1
OM_EVT := $(R) eval-tokenizer --future-frames 8 --batch-size 8 --max-batches 5
OM_VAL := --data $(DATA) --split val
OM_HELDOUT := --data out/data/heldout.zarr --split all
object-motion: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	$(R) sim --tasks family:train --episodes 6 --val-episodes 1 --seed 11 --out out/data/train46.zarr
	$(R) sim --tasks family:heldout --episodes 0 --val-episodes 10 --seed 7 --out out/data/heldout.zarr
	$(R) motion-oracle --data $(DATA) --split val --out $(OM)/oracle_val
	$(R) motion-oracle --data out/data/heldout.zarr --split all --out $(OM)/oracle_heldout
	$(R) train-tokenizer $(OM_TOK) --out $(OM)/tok_object --set model.object_motion=true --set loss.object_layer=1.0 \
	  --set loss.object_shift=0.1 --set train.object_motion_lr_scale=10 \
	  --set train.object_layer_warmup=2000
	$(R) train-tokenizer $(OM_TOK) --out $(OM)/tok_control
	# tokenizer rows: both tokenizers, and the object layer with shifts under 1 px as none and with the exact shift
	$(OM_EVT) $(OM_VAL) --checkpoint $(OM)/tok_control/tokenizer --out $(OM)/tok_eval/control_val.json
	$(OM_EVT) $(OM_HELDOUT) --checkpoint $(OM)/tok_control/tokenizer --out $(OM)/tok_eval/control_heldout.json
	$(OM_EVT) $(OM_VAL) --checkpoint $(OM)/tok_object/tokenizer --out $(OM)/tok_eval/object_val.json
	$(OM_EVT) $(OM_HELDOUT) --checkpoint $(OM)/tok_object/tokenizer --out $(OM)/tok_eval/object_heldout.json
	$(OM_EVT) $(OM_VAL) --checkpoint $(OM)/tok_object/tokenizer --object-min-shift 1 --out $(OM)/tok_eval/object_min1_val.json
	$(OM_EVT) $(OM_HELDOUT) --checkpoint $(OM)/tok_object/tokenizer --object-min-shift 1 --out $(OM)/tok_eval/object_min1_heldout.json
	$(OM_EVT) $(OM_VAL) --checkpoint $(OM)/tok_object/tokenizer --object-shift oracle --out $(OM)/tok_eval/object_oracle_val.json
	$(OM_EVT) $(OM_HELDOUT) --checkpoint $(OM)/tok_object/tokenizer --object-shift oracle --out $(OM)/tok_eval/object_oracle_heldout.json
	for t in object control; do \
	  $(R) train-ar $(MO_AR) --tokenizer $(OM)/tok_$$t/tokenizer --out $(OM)/ar_$$t && \
	  $(R) export $(OM)/ar_$$t/world_model $(OM)/$$t --half --force || exit 1; done
	$(R) export $(OM)/ar_object/world_model $(OM)/object_min1 --half --force --object-min-shift 1
	$(R) evaluate --checkpoint $(OM)/object --ablation "object layer, shifts under 1 px as none=$(OM)/object_min1" \
	  --ablation "same budget, no object layer=$(OM)/control" --ablation "shipped default=models/default/world_model" \
	  --data $(DATA) $(MO_EVAL) --split val --out $(OM)/eval_val
	$(R) evaluate --checkpoint $(OM)/object --ablation "object layer, shifts under 1 px as none=$(OM)/object_min1" \
	  --ablation "same budget, no object layer=$(OM)/control" --ablation "shipped default=models/default/world_model" \
	  --data out/data/heldout.zarr $(MO_EVAL) --out $(OM)/eval_heldout

# The object's shift coded at the encoder (docs/model.md "A coded shift"): the object layer's tokenizer of
# `make object-motion` with its shift found by block matching against the future frame (eval-tokenizer
# --object-shift code, no retraining), then fine-tuned with model.object_code (two shift tokens per future frame),
# its world model (the shipped default's transformer, widened to the new tokens, the same 300 steps as the others)
# and one table beside the others on held-out layouts. Needs `make object-motion` first; every step resumes.
OC_TOK := $(MO_TOK) --init $(OM)/tok_object/tokenizer --set model.motion=true --set model.motion_gate=true \
  --set loss.warp=0.5 --set loss.flow_object=0.1 --set model.object_motion=true --set model.object_code=true \
  --set loss.object_layer=1.0
object-code: setup
	test -f $(OM)/tok_object/tokenizer.safetensors && test -f $(OM)/control.safetensors || $(MAKE) object-motion
	$(OM_EVT) $(OM_VAL) --checkpoint $(OM)/tok_object/tokenizer --object-shift code --out $(OM)/tok_eval/object_code_val.json
	$(OM_EVT) $(OM_HELDOUT) --checkpoint $(OM)/tok_object/tokenizer --object-shift code --out $(OM)/tok_eval/object_code_heldout.json
	# code0: the object layer's own weights with object_code on (one step at lr 1e-9: the control's tokenizer
	# budget); code: 200 more tokenizer steps with it
	$(R) train-tokenizer $(OC_TOK) --steps 1 --set train.lr=1.0e-9 --set train.warmup_steps=0 --out $(OM)/tok_code0
	$(R) train-tokenizer $(OC_TOK) --steps 200 --out $(OM)/tok_code
	$(OM_EVT) $(OM_VAL) --checkpoint $(OM)/tok_code/tokenizer --out $(OM)/tok_eval/code_val.json
	$(OM_EVT) $(OM_HELDOUT) --checkpoint $(OM)/tok_code/tokenizer --out $(OM)/tok_eval/code_heldout.json
	for t in code0 code; do \
	  $(R) train-ar $(MO_AR) --tokenizer $(OM)/tok_$$t/tokenizer --out $(OM)/ar_$$t && \
	  $(R) export $(OM)/ar_$$t/world_model $(OM)/$$t --half --force || exit 1; done
	$(R) export $(OM)/ar_code0/world_model $(OM)/code0_t1 --half --force --code-temperature 1
	# then the coded-shift world model and its control resumed to 900 transformer steps (copies of the run folders)
	for t in code0 control; do test -d $(OM)/ar_$${t}_900 || cp -r $(OM)/ar_$$t $(OM)/ar_$${t}_900; \
	  $(R) train-ar $(MO_AR) --steps 900 --tokenizer $(OM)/tok_$$t/tokenizer --out $(OM)/ar_$${t}_900 && \
	  $(R) export $(OM)/ar_$${t}_900/world_model $(OM)/$${t}_900 --half --force || exit 1; done
	for t in code0 code0_t1 code code0_900 control_900; do \
	  $(R) evaluate --checkpoint $(OM)/$$t --data $(DATA) $(MO_EVAL) --split val --out $(OM)/eval_val_$$t && \
	  $(R) evaluate --checkpoint $(OM)/$$t --data out/data/heldout.zarr $(MO_EVAL) --out $(OM)/eval_heldout_$$t \
	  || exit 1; done

# The object's shift predicted from the scene's geometry (docs/model.md "A shift predictor"): the coded-shift world
# model of `make object-code` (300 transformer steps, `ar_code0`) with model.shift_predictor trained alone on its
# token cache (the transformer's weights unchanged), predicting the shift's steps and, in a second run, the shift
# itself (shift_target total); then each beside the transformer's own shift on held-out layouts. Needs
# `make object-code`'s first world model; every step resumes. The measured run started from the motion default
# (`--init models/default/world_model` in MO_AR); the shipped default is now this recipe's output (ar_more_600),
# so rerunning it outside `make default-checkpoint` fine-tunes that further.
SP_STEPS ?= 2000
SP_TRAIN := --data out/data/train46.zarr --tokenizer $(OM)/tok_code0/tokenizer --init $(OM)/ar_code0/world_model \
  --steps $(SP_STEPS) --batch-size 64 --set model.shift_predictor=true --set train.shift_only=true \
  --set train.lr=2.0e-3 --set train.warmup_steps=50 --set train.val_every=500 --set train.ckpt_every=250 \
  --set train.window_stride=2
shift-predictor: setup
	test -f $(OM)/ar_code0/world_model.safetensors || $(MAKE) object-code
	test -f $(OM)/code0.safetensors || $(R) export $(OM)/ar_code0/world_model $(OM)/code0 --half --force
	# the same tokenizer and windows as ar_code0: its token cache is reused
	for t in step total; do d=$(OM)/ar_shift_$$t; test -d $$d || { mkdir -p $$d && cp $(OM)/ar_code0/tokens_*.npz $$d/; }; \
	  $(R) train-ar $(SP_TRAIN) --set model.shift_target=$$t --out $$d && \
	  $(R) export $$d/world_model $(OM)/shift_$$t --half --force || exit 1; done
	# then the transformer under the 'step' predictor retrained to keep held-out depth, at ar_code0's budget (300
	# steps): with attention dropout 0.1, and on twice the layouts (6 more episodes of each training task); the
	# trained predictor is moved onto each (export --shift-predictor: it never reads the transformer)
	$(R) sim --tasks family:train --episodes 6 --val-episodes 0 --seed 13 --out out/data/train46b.zarr
	test -d $(OM)/ar_drop || { mkdir -p $(OM)/ar_drop && cp $(OM)/ar_code0/tokens_*.npz $(OM)/ar_drop/; }
	$(R) train-ar $(MO_AR) --tokenizer $(OM)/tok_code0/tokenizer --set model.dropout=0.1 --out $(OM)/ar_drop
	$(R) train-ar $(MO_AR) --data out/data/train46.zarr,out/data/train46b.zarr --tokenizer $(OM)/tok_code0/tokenizer \
	  --out $(OM)/ar_more
	# and that run resumed to 600 steps (a copy of its folder; the schedule restarts at step 300)
	test -d $(OM)/ar_more_600 || cp -r $(OM)/ar_more $(OM)/ar_more_600
	$(R) train-ar $(MO_AR) --steps 600 --data out/data/train46.zarr,out/data/train46b.zarr \
	  --tokenizer $(OM)/tok_code0/tokenizer --out $(OM)/ar_more_600
	# and three times the layouts (6 more episodes per task again), 300 steps
	$(R) sim --tasks family:train --episodes 6 --val-episodes 0 --seed 15 --out out/data/train46c.zarr
	$(R) train-ar $(MO_AR) --data out/data/train46.zarr,out/data/train46b.zarr,out/data/train46c.zarr \
	  --tokenizer $(OM)/tok_code0/tokenizer --out $(OM)/ar_more3
	for t in drop more more_600 more3; do $(R) export $(OM)/ar_$$t/world_model $(OM)/shift_$$t --half --force \
	  --shift-predictor $(OM)/shift_step || exit 1; done
	for t in code0 shift_step shift_total shift_drop shift_more shift_more_600 shift_more3; do \
	  $(R) evaluate --checkpoint $(OM)/$$t --data $(DATA) $(MO_EVAL) --split val --out $(OM)/eval_val_$$t && \
	  $(R) evaluate --checkpoint $(OM)/$$t --data out/data/heldout.zarr $(MO_EVAL) --out $(OM)/eval_heldout_$$t \
	  || exit 1; done
	$(R) sim --config config/sim_long.yaml --tasks family:heldout --episodes 0 --val-episodes 5 --seed 7 \
	  --out out/data/long_heldout.zarr
	for t in shift_more shift_more_600; do $(R) evaluate --checkpoint $(OM)/$$t --data out/data/long_heldout.zarr \
	  --horizon 64 --no-action-following --slide imagined $(MO_EVAL) --out $(OM)/eval_long_heldout_$$t || exit 1; done
	# anchored slides (docs/model.md "Anchored slides"), with the predicted and with the rendered (recorded) masks
	for m in predicted rendered; do $(R) evaluate --checkpoint $(OM)/shift_more_600 --data out/data/long_heldout.zarr \
	  --horizon 64 --no-action-following --slide anchored --future-masks $$m $(MO_EVAL) \
	  --out $(OM)/eval_long_heldout_anchored_$$m || exit 1; done
	# the 'step' predictor trained again on three times the layouts (ar_more3's token cache), moved onto ar_more_600
	d=$(OM)/ar_shift_step3; test -d $$d || { mkdir -p $$d && cp $(OM)/ar_more3/tokens_*.npz $$d/; }; \
	  $(R) train-ar $(SP_TRAIN) --data out/data/train46.zarr,out/data/train46b.zarr,out/data/train46c.zarr \
	  --set model.shift_target=step --out $$d
	$(R) export $(OM)/ar_more_600/world_model $(OM)/shift_more_600_sp3 --half --force \
	  --shift-predictor $(OM)/ar_shift_step3/world_model
	$(R) evaluate --checkpoint $(OM)/shift_more_600_sp3 --data $(DATA) $(MO_EVAL) --split val \
	  --out $(OM)/eval_val_shift_more_600_sp3
	$(R) evaluate --checkpoint $(OM)/shift_more_600_sp3 --data out/data/heldout.zarr $(MO_EVAL) \
	  --out $(OM)/eval_heldout_shift_more_600_sp3
	# three times the layouts, resumed to 600 steps (a copy of ar_more3's folder), with the 'step' predictor
	test -d $(OM)/ar_more3_600 || cp -r $(OM)/ar_more3 $(OM)/ar_more3_600
	$(R) train-ar $(MO_AR) --steps 600 --data out/data/train46.zarr,out/data/train46b.zarr,out/data/train46c.zarr \
	  --tokenizer $(OM)/tok_code0/tokenizer --out $(OM)/ar_more3_600
	$(R) export $(OM)/ar_more3_600/world_model $(OM)/shift_more3_600 --half --force --shift-predictor $(OM)/shift_step
	$(R) evaluate --checkpoint $(OM)/shift_more3_600 --data out/data/heldout.zarr $(MO_EVAL) \
	  --out $(OM)/eval_heldout_shift_more3_600
	# where the policy looks: whole validation episodes imagined with each slide, as DP3 clouds
	for s in anchored imagined; do $(R) eval-clouds --checkpoint $(OM)/shift_more_600 --data $(DATA) --split val \
	  --slide $$s --out $(OM)/clouds_default_$$s || exit 1; done
	# the samples' noise: the same 40 held-out windows with another sampling seed
	for t in shift_more_600; do $(R) evaluate --checkpoint $(OM)/$$t --data out/data/heldout.zarr $(MO_EVAL) --seed 1 \
	  --out $(OM)/eval_heldout_$${t}_seed1 || exit 1; done
	# the scene behind the arm (docs/model.md "The place the arm left"): the 2x- and the 3x-layout transformer (with
	# the 3x-layout predictor) with the scene plate, a decode-time switch; the second is the default's
	$(R) export $(OM)/ar_more3_600/world_model $(OM)/shift_more3_600_sp3 --half --force \
	  --shift-predictor $(OM)/ar_shift_step3/world_model
	$(R) export $(OM)/shift_more_600 $(OM)/default_scene --force --scene-plate on
	$(R) export $(OM)/shift_more3_600_sp3 $(OM)/more3_sp3_scene --force --scene-plate on
	for t in shift_more3_600_sp3 default_scene more3_sp3_scene; do \
	  $(R) evaluate --checkpoint $(OM)/$$t --data $(DATA) $(MO_EVAL) --split val --out $(OM)/eval_val_$$t && \
	  $(R) evaluate --checkpoint $(OM)/$$t --data out/data/heldout.zarr $(MO_EVAL) --out $(OM)/eval_heldout_$$t \
	  || exit 1; done
	for t in shift_more3_600_sp3 more3_sp3_scene; do $(R) evaluate --checkpoint $(OM)/$$t --data out/data/heldout.zarr \
	  $(MO_EVAL) --future-masks both --out $(OM)/eval_heldout_$${t}_masks_both || exit 1; done
	$(R) evaluate --checkpoint $(OM)/more3_sp3_scene --data out/data/heldout.zarr $(MO_EVAL) --seed 1 \
	  --out $(OM)/eval_heldout_more3_sp3_scene_seed1
	for m in predicted rendered; do $(R) evaluate --checkpoint $(OM)/more3_sp3_scene --data out/data/long_heldout.zarr \
	  --horizon 64 --no-action-following --slide anchored --future-masks $$m $(MO_EVAL) \
	  --out $(OM)/eval_long_heldout_more3_sp3_scene_anchored_$$m || exit 1; done
	$(R) evaluate --checkpoint $(OM)/shift_more3_600_sp3 --data out/data/long_heldout.zarr --horizon 64 \
	  --no-action-following --slide anchored $(MO_EVAL) --out $(OM)/eval_long_heldout_shift_more3_600_sp3_anchored_predicted

# Off-demo actions for the reward head (docs/mbrl.md "Off-demo actions"): noisy scripted episodes of push and
# drawer-open (rodyn sim --action-noise), the shipped default's transformer fine-tuned on them beside the demos
# (its own tokenizer half), the planner's score agreement of both models, and MPC with the fine-tune on 5
# layouts per task. Every step resumes.
NZ := out/noisy
reward-coverage: setup
	$(R) sim --episodes 50 --val-episodes 5 --seed 1 --out $(DATA)
	for s in 0.3 0.6; do $(R) sim --tasks push,drawer-open --action-noise $$s --episodes 25 --val-episodes 1 \
	  --seed 21 --workers 1 --out $(NZ)/noisy_$$s.zarr || exit 1; done
	$(R) train-ar --data $(DATA),$(NZ)/noisy_0.3.zarr,$(NZ)/noisy_0.6.zarr --tokenizer models/default/world_model \
	  --init models/default/world_model --steps 300 --set train.lr=4.0e-4 --set train.warmup_steps=20 \
	  --set train.ckpt_every=50 --set train.val_every=100 --out $(NZ)/ar
	$(R) export $(NZ)/ar/world_model $(NZ)/world_model --half --force
	$(R) mpc --agreement-only --out $(NZ)/agree_default --set world_model=models/default/world_model
	$(R) mpc --agreement-only --out $(NZ)/agree_noisy --set world_model=$(NZ)/world_model
	$(R) mpc --out $(NZ)/mpc --set world_model=$(NZ)/world_model --set layouts=5 --set 'variants=[world_model]' \
	  --set agreement_layouts=0

# Same-state contrasts for the reward head (docs/mbrl.md "Same-state contrasts"): 8 random candidate plans from
# 4 real states of each of 16 layouts of push and drawer-open (rodyn sim --branches), the noisy fine-tune's recipe
# with those clips added (every 4th window of the longer episodes, so a quarter of the windows are branch clips),
# its score agreement, and MPC with it on 5 layouts per task. Every step resumes.
BR := out/branches
reward-branches: reward-coverage
	$(R) sim --tasks push,drawer-open --episodes 16 --val-episodes 0 --branches 8 --seed 31 --workers 1 \
	  --out $(BR)/branches.zarr
	$(R) train-ar --data $(DATA),$(NZ)/noisy_0.3.zarr,$(NZ)/noisy_0.6.zarr,$(BR)/branches.zarr \
	  --tokenizer models/default/world_model --init models/default/world_model --steps 300 --set train.lr=4.0e-4 \
	  --set train.warmup_steps=20 --set train.ckpt_every=50 --set train.val_every=100 --set train.window_stride=4 \
	  --out $(BR)/ar
	$(R) export $(BR)/ar/world_model $(BR)/world_model --half --force
	$(R) mpc --agreement-only --out $(BR)/agree --set world_model=$(BR)/world_model
	$(R) mpc --out $(BR)/mpc --set world_model=$(BR)/world_model --set layouts=5 --set 'variants=[world_model]' \
	  --set agreement_layouts=0

# Regenerates the small sample data shipped in samples/ (see samples/README.md).
samples: setup
	rm -rf samples/metaworld_64.zarr samples/metaworld_push_bag out/samples
	$(PY) -m rodyn_ros.cli sim --episodes 2 --val-episodes 1 --seed 0 --out samples/metaworld_64.zarr
	$(PY) -m rodyn_ros.cli sim --tasks push --episodes 1 --val-episodes 0 --seed 0 \
	  --out out/samples/push.zarr --bag out/samples/bags
	mv out/samples/bags/push_train_00000_seed0 samples/metaworld_push_bag

clean:
	rm -rf $(VENV) out build *.egg-info .pytest_cache .ruff_cache

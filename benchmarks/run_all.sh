#!/usr/bin/env bash
# Every number in benchmarks/README.md, reproduced. Heavy: run on a quiet machine (2 cores: ~1-2 hours).
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=benchmarks/results
mkdir -p "$OUT"
DATA=${AVLN_DATA_DIR:-../shared/data}

# real R2R statistics (navigable views, k-extension kept fractions)
for ds in r2r reverie cvdn; do for split in val_seen val_unseen; do
  avln stats $ds --split $split --data-dir "$DATA" --json > "$OUT/stats_${ds}_${split}.json"
done; done

# encoder micro-benchmarks: MACs reduction vs wall speedup, fp32 and bf16
avln bench encoder --model vit-b16 --k 4 --panoramas 4 --data-dir "$DATA" --out "$OUT/bench_vit_b16_k4.json"
avln bench encoder --model vit-tiny --k 4 --panoramas 12 --repeats 2 --threads 1 --weights src/avln/checkpoints/reference.pt --data-dir "$DATA" --out "$OUT/bench_vit_tiny_k4.json"

# the embedded world and the paper's tables on it
[ -f worlds/default/world.json ] || avln world build --preset default --out worlds/default
# the side-view study (issue 18): navigable-only / random / kext, landmark visibility, landmark masking
python benchmarks/side_views.py --world worlds/default --threads 1 --out "$OUT/side_views.json"
avln eval --world worlds/default --threads 1 --lsh-cache honest,paper --json "$OUT/eval_paper_methods.json"
avln eval --world worlds/default --threads 1 --online --limit 40 --lsh-cache honest,paper --json "$OUT/eval_paper_methods_timed.json"
python benchmarks/encoder_timing_paths.py --world worlds/default --limit 40 --repeats 2 --lsh-cache paper --json "$OUT/encoder_timing_paths.json"
python benchmarks/encoder_timing_paths.py --world worlds/default --limit 20 --repeats 3 --methods base,kext,kext+lsh --lsh-cache honest,paper --json "$OUT/encoder_timing_honest.json"
# each overhead (hash, lookup, insert, exit check, merge) beside encode time, against the four files at fd99b04 (issue 39)
PREV39="--previous fd99b04 --previous-files models/vit.py,models/tome_patch.py,mechanisms/lsh.py,mechanisms/tome.py"
OMP_NUM_THREADS=1 python benchmarks/encoder_timing_paths.py --world worlds/default --limit 15 --repeats 1 --threads 1 --lsh-cache honest,paper --methods base,kext,kext+thresholds,kext+lsh,all,nav-only,nav-only+tome,kext+tome $PREV39 --previous-methods "kext+thresholds,kext+lsh[honest],kext+lsh[paper],all[honest],all[paper],nav-only+tome,kext+tome" --json "$OUT/encoder_timing_overheads.json"
OMP_NUM_THREADS=1 python benchmarks/encoder_timing_paths.py --world worlds/default --model vit-b16 --limit 1 --max-panoramas 2 --repeats 1 --threads 1 --lsh-cache paper --methods base,kext,kext+thresholds,kext+lsh $PREV39 --previous-methods kext+thresholds,kext+lsh --json "$OUT/encoder_timing_overheads_vit_b16.json"
# the cache designs on the train houses and the hit-rate ceiling (issue 19)
avln eval --world worlds/default --threads 1 --methods base --split val_seen --json "$OUT/base_val_seen.json"
python benchmarks/cache_curves.py --world worlds/default --trajectories "$OUT/base_val_seen.episodes.jsonl" --json "$OUT/cache_curves.json"
python benchmarks/cache_ceiling.py --world worlds/default --trajectories "$OUT/base_val_seen.episodes.jsonl" --json "$OUT/cache_ceiling_val_seen.json"
avln eval --world worlds/default --methods base,kext --k 1..6 --json "$OUT/eval_k_sweep.json"
avln eval --world worlds/default --methods base,kext+thresholds --aggressiveness 0,0.007,0.009,0.015,0.022 --json "$OUT/eval_a_sweep.json"
avln eval --world worlds/default --methods base,kext,kext+lsh --lsh-cache honest,paper --lsh-threshold 0.8,0.85,0.9,0.95 --json "$OUT/eval_lsh_sweep.json"
avln eval --world worlds/default --threads 1 --online --limit 20 --methods base,kext+lsh --lsh-metric cosine,vit1 --json "$OUT/eval_lsh_metric_timed.json"
avln eval --world worlds/default --methods base,mue --mue-threshold 0.9,0.95,0.97,0.98,0.99,0.995 --json "$OUT/eval_mue_sweep.json"
avln eval --world worlds/default --methods base,combinations --json "$OUT/eval_combinations.json"
avln eval --world worlds/default --dataset r2r_back --methods base,kext,kext+thresholds,all --lsh-cache honest,paper --json "$OUT/eval_r2r_back.json"
avln eval --world worlds/default --dataset r2r_last --methods base,kext,kext+thresholds,all --lsh-cache honest,paper --json "$OUT/eval_r2r_last.json"
avln calibrate --world worlds/default --max-sr-drop 0.05 --json "$OUT/calibrate.json"
[ -f worlds/calib/world.json ] || avln world build --preset default --seed 2 --houses 16 --out worlds/calib
avln calibrate --world worlds/calib --split train --relative --max-sr-drop 0.05 --k-values 1..4,6 --a-values 0,0.007,0.015,0.022 --lsh-values off,0.9,0.95 --json "$OUT/calibrate_heldout.json"
# session 9 (point rule, paper cache, 252 episodes), kept in results/ and not re-run in session 10; the
# session-10 held-out calibration above chooses nothing, so there is no calibrated setting to check:
# avln eval --world worlds/default --threads 1 --methods base,kext+thresholds+lsh --k 1 --aggressiveness 0.022 --lsh-threshold 0.8 --json "$OUT/eval_calibrated_val_unseen.json"
# avln eval --world worlds/default --threads 1 --methods base,kext+thresholds+lsh --k 2 --aggressiveness 0.022 --lsh-threshold 0.8 --json "$OUT/eval_calibrated_heldout_val_unseen.json"
avln robustness --world worlds/default --out "$OUT/robustness" --limit 20 --lsh-cache honest,paper
python -m avln.continuous.evaluate --world worlds/default --agent ce --methods base,sgm,sgm+lsh,random,oracle --lsh-cache honest,paper --per-path 1 --threads 1 --json "$OUT/eval_continuous.json"
# continuous VLN with a real baseline (issue 22, session 13): the image SGM, the discrete agents transferred, off-node ViT cost
python -m avln.continuous.image_sgm --world worlds/default --train-poses 900 --val-poses 200 --epochs 6 --out "$OUT/continuous/sgm_image.pt" --report "$OUT/continuous/sgm_image_train.json"
python -m avln.continuous.evaluate --world worlds/default --agent reference --image-sgm src/avln/checkpoints/sgm_image.pt --methods sgm,random,oracle,base,sgm+lsh --lsh-cache honest,paper --per-path 1 --stride 4 --compare-agents ce,duet --compare-methods sgm --discrete-log "$OUT/eval_combinations.episodes.jsonl,duet=$OUT/duet/eval_combinations.episodes.jsonl" --threads 1 --json "$OUT/continuous/transfer.json"
python -m avln.continuous.evaluate --world worlds/default --agent reference --methods sgm --per-path 1 --stride 4 --max-decisions 15 --discrete-log "$OUT/eval_combinations.episodes.jsonl" --threads 1 --json "$OUT/continuous/transfer_15_decisions.json"
python -m avln.continuous.offnode --world worlds/default --nodes 30 --json "$OUT/continuous/offnode_vit.json"
# the DUET-like agent (issue 20; session 11): train (needs worlds/pretrain), then its tables in two processes
[ -f worlds/pretrain/world.json ] || avln world build --preset pretrain --out worlds/pretrain
avln train duet --world worlds/default --out runs/duet --threads 1 --procs 1 --seed 1 --feat-dropout 0.4 --env-dropout --agent-world worlds/pretrain --teacher-iters 1000 --mixed-iters 2000 --install
python benchmarks/sweeps.py --threads 1 \
  "--world worlds/default --agent duet --lsh-cache honest,paper --json $OUT/duet/eval_paper_methods.json" \
  "--world worlds/default --agent duet --methods base,kext --k 0,1,2,4,6 --json $OUT/duet/eval_k_sweep.json"
python benchmarks/sweeps.py --threads 1 \
  "--world worlds/default --agent duet --split val_seen --methods base --json $OUT/duet/base_val_seen.json" \
  "--world worlds/default --agent duet --methods base,combinations --json $OUT/duet/eval_combinations.json"
avln calibrate --world worlds/calib --split train --agent duet --relative --max-sr-drop 0.05 --k-values 1..4,6 --a-values 0,0.007,0.015,0.022 --lsh-values off,0.9,0.95 --json "$OUT/duet/calibrate_heldout.json" || true
avln eval --world worlds/default --threads 1 --agent duet --methods base,kext+thresholds --k 1 --aggressiveness 0.015 --json "$OUT/duet/eval_calibrated_heldout_val_unseen.json"
# session 12: the DUET-like agent's remaining tables (one process per bank: sweeps.py shares it)
python benchmarks/sweeps.py --threads 1 \
  "--world worlds/default --agent duet --methods base,kext+thresholds --aggressiveness 0,0.007,0.009,0.015,0.022 --json $OUT/duet/eval_a_sweep.json" \
  "--world worlds/default --agent duet --methods base,kext,kext+lsh --lsh-cache paper --lsh-threshold 0.8,0.85,0.9,0.95 --json $OUT/duet/eval_lsh_sweep.json" \
  "--world worlds/default --agent duet --dataset r2r_last --methods base,kext,kext+thresholds,all --lsh-cache honest,paper --json $OUT/duet/eval_r2r_last.json" \
  "--world worlds/default --agent duet --dataset r2r_back --methods base,kext,kext+thresholds,all --lsh-cache honest,paper --json $OUT/duet/eval_r2r_back.json" \
  "--world worlds/default --agent duet --methods base,kext+lsh --lsh-cache paper --lsh-metric cosine,vit1 --json $OUT/duet/eval_lsh_metric.json"
# the DUET-like agent under image corruptions (issue 20; sessions 12-13)
avln robustness --world worlds/default --agent duet --out "$OUT/duet/robustness" --limit 20 --lsh-cache honest,paper --threads 1
# one setting for both agents, on held-out houses (issue 20)
python benchmarks/joint_calibration.py --world worlds/calib --split train --agents reference,duet --relative --max-sr-drop 0.05 --k-values 0..4,6 --a-values 0,0.007,0.015,0.022 --lsh-values off,0.9,0.95 --json "$OUT/calibrate_joint_heldout.json"
# peers, token merging and the frontier (issue 25)
python benchmarks/sweeps.py --threads 1 \
  "--world worlds/default --methods base,nav-only+tome --json $OUT/tome/eval_nav_only_tome_val_unseen.json" \
  "--world worlds/default --agent duet --methods base,nav-only+tome --json $OUT/tome/eval_duet_nav_only_tome_val_unseen.json"
python benchmarks/encoder_timing_paths.py --world worlds/default --limit 20 --repeats 3 --methods base,nav-only,nav-only+tome,kext,kext+tome,kext+thresholds+tome --json "$OUT/tome/encoder_timing_frontier.json"
python benchmarks/frontier.py $OUT/eval_paper_methods.json $OUT/eval_k_sweep.json $OUT/eval_a_sweep.json $OUT/eval_combinations.json $OUT/side_views.json $OUT/tome/eval_nav_only_tome_val_unseen.json --title "reference agent, val_unseen (1092)" --json "$OUT/frontier_reference.json"
python benchmarks/frontier.py $OUT/duet/eval_paper_methods.json $OUT/duet/eval_k_sweep.json $OUT/duet/eval_a_sweep.json $OUT/duet/eval_combinations.json $OUT/duet/eval_lsh_sweep.json $OUT/duet/eval_calibrated_heldout_val_unseen.json $OUT/tome/eval_duet_nav_only_tome_val_unseen.json --title "DUET-like agent, val_unseen (1092)" --json "$OUT/duet/frontier.json"
# CPU backends (issue 24): see benchmarks/README.md "CPU backends" for its commands
# the paper's six benchmarks (issue 21, session 13): object sidecars, generated tasks, task fine-tunes, grounding heads, tables
avln world objects --world worlds/default
avln world tasks --world worlds/default --kind reverie --kind soon --kind cvdn
python benchmarks/objects_check.py --scans house00,house05,house20,house30
avln train finetune --task r2r_back --world worlds/default --out runs/ft_back --features-from runs/duet --agent-world worlds/pretrain --teacher-iters 100 --mixed-iters 150 --eval-every 125 --eval-items 200 --seed 0 --threads 1
avln train finetune --task cvdn --world worlds/default --out runs/ft_cvdn --features-from runs/duet --agent-world worlds/pretrain --teacher-iters 100 --mixed-iters 150 --eval-every 125 --eval-items 200 --seed 0 --threads 1
python benchmarks/sweeps.py --threads 1 \
  "--world worlds/default --dataset r2r_back --checkpoint reference_r2r_back --methods base,kext,all --lsh-cache honest,paper --json $OUT/tasks/r2r_back_reference.json" \
  "--world worlds/default --dataset cvdn --checkpoint reference_cvdn --methods base,kext,all --lsh-cache honest,paper --json $OUT/tasks/cvdn_reference.json"
python benchmarks/tasks_grounding.py --world worlds/default --threads 1 --suffix _r2r_trained
# session 14: task-trained agents for the other four tasks, then the calibrated rows
avln world objects --world worlds/pretrain
avln train finetune --task reverie,soon --world worlds/default --out runs/ft_objnav_aw --features-from runs/duet --agent-world worlds/pretrain --aug-paths 60 --teacher-iters 100 --mixed-iters 150 --eval-every 125 --eval-items 150 --seed 0 --threads 1
avln train duet-finetune --task r2r_back,cvdn,reverie,soon --world worlds/default --out runs/ft_duet_tasks --features-from runs/duet --agent-world worlds/pretrain --teacher-iters 100 --mixed-iters 150 --eval-every 125 --eval-items 50 --paired-items 300 --check-items 10 --seed 0 --threads 1 --name duet_tasks --install
python benchmarks/tasks_grounding.py --world worlds/default --threads 1 --checkpoint reference=reference_reverie_soon --checkpoint duet=duet_tasks --bank runs/grounding_bank.h5
python benchmarks/sweeps.py --threads 1 --bank runs/eval_bank_default.h5 \
  "--world worlds/default --dataset r2r_back --agent duet --checkpoint duet_tasks --methods base,kext,all --lsh-cache honest,paper --json $OUT/tasks/r2r_back_duet.json" \
  "--world worlds/default --dataset cvdn --agent duet --checkpoint duet_tasks --methods base,kext,all --lsh-cache honest,paper --json $OUT/tasks/cvdn_duet.json"
# calibrated rows: the joint held-out calibration's setting (k = 0) on every task
python benchmarks/sweeps.py --threads 1 --bank runs/eval_bank_default.h5 \
  "--world worlds/default --dataset r2r --methods base,kext --k 0 --json $OUT/tasks/r2r_reference_calibrated.json" \
  "--world worlds/default --dataset r2r --agent duet --methods base,kext --k 0 --json $OUT/tasks/r2r_duet_calibrated.json" \
  "--world worlds/default --dataset r2r_last --methods base,kext --k 0 --json $OUT/tasks/r2r_last_reference_calibrated.json" \
  "--world worlds/default --dataset r2r_last --agent duet --methods base,kext --k 0 --json $OUT/tasks/r2r_last_duet_calibrated.json" \
  "--world worlds/default --dataset r2r_back --checkpoint reference_r2r_back --methods base,kext --k 0 --json $OUT/tasks/r2r_back_reference_calibrated.json" \
  "--world worlds/default --dataset cvdn --checkpoint reference_cvdn --methods base,kext --k 0 --json $OUT/tasks/cvdn_reference_calibrated.json"
python benchmarks/sweeps.py --threads 1 --bank runs/grounding_bank.h5 \
  "--world worlds/default --dataset reverie --checkpoint reference_reverie_soon --methods base,kext --k 0 --json $OUT/tasks/reverie_reference_calibrated.json" \
  "--world worlds/default --dataset soon --checkpoint reference_reverie_soon --methods base,kext --k 0 --json $OUT/tasks/soon_reference_calibrated.json" \
  "--world worlds/default --dataset reverie --agent duet --checkpoint duet_tasks --methods base,kext --k 0 --json $OUT/tasks/reverie_duet_calibrated.json" \
  "--world worlds/default --dataset soon --agent duet --checkpoint duet_tasks --methods base,kext --k 0 --json $OUT/tasks/soon_duet_calibrated.json" \
  "--world worlds/default --dataset r2r_back --agent duet --checkpoint duet_tasks --methods base,kext --k 0 --json $OUT/tasks/r2r_back_duet_calibrated.json" \
  "--world worlds/default --dataset cvdn --agent duet --checkpoint duet_tasks --methods base,kext --k 0 --json $OUT/tasks/cvdn_duet_calibrated.json"
python benchmarks/six_benchmarks.py

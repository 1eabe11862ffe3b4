# `make demo` / `dppipe demo`: the whole path on the embedded default, small enough for a 2-core CPU.
# Human demonstrations are filmed in the simulated world (synth), then every stage runs on them.
name: demo
sources:
  pretrain: ../../cache/demo/videos_pretrain   # the diverse synthetic corpus (no contacts)
  task: ../../cache/demo/videos_task           # pick-and-place demonstrations of the five objects
synth:
  pretrain: {task: pick-place, diverse: true, episodes: 6, seed: 100, resolution: [320, 180],
             objects: [bottle, box, ball, towel, teddy]}
  # two per object, from start cells 0 and 1 (episode i starts in cell (i // 5) % 4), where deploy tries them;
  # 640x360: at 320x180 what extraction makes of these demonstrations replays on the robot 0 times in 5
  task: {task: pick-place, episodes: 10, seed: 0, resolution: [640, 360],
         objects: [bottle, box, ball, towel, teddy]}
steps:
  # --- pretraining corpus: extraction without contacts, then pretrain
  - {id: ingest_pre, stage: ingest, sources: pretrain}
  - {id: hand_track_pre, stage: hand_track, inputs: {source: ingest_pre}}
  - {id: segment_pre, stage: segment, inputs: {source: ingest_pre, hand: hand_track_pre}}
  - {id: depth_lift_pre, stage: depth_lift, inputs: {source: ingest_pre, masks: segment_pre}}
  - id: tokenize_pre
    stage: tokenize
    inputs: {objects: depth_lift_pre, hand: hand_track_pre, source: ingest_pre}
  - id: pretrain
    stage: train
    # frame target+world: the hand relative to where the target stood at the start, plus its world position
    # (not the paper's world frame; on the ground-truth route it reached and lifted the target far more often)
    params: {stage: pretrain, steps: 800, batch_size: 32, lr: 5.0e-4, warmup_steps: 50, hand_noise: 0.05, idle_m: 0.001,
             n_layer: 2, n_head: 2, n_embd: 64, pointnet_width: 64, frame: target+world}
    inputs: {dataset: tokenize_pre}
    ref: demo/pretrain
  # --- task demonstrations: extraction, automatic contacts, fine-tuning with the contact channel
  - {id: ingest, stage: ingest, sources: task}
  - {id: hand_track, stage: hand_track}
  - {id: segment, stage: segment}
  - {id: depth_lift, stage: depth_lift}
  # the human trajectories on the robot hand (offline IK; `dppipe retarget`), with a feasibility report
  - {id: ik_retarget, stage: ik_retarget, params: {solver: mujoco}}  # batch 1 per trajectory: ~3x faster on a CPU, same result
  # a person's reviewed labels (`dppipe annotate-contacts --serve`) replace the proposal where they exist
  - {id: contact_annotate, stage: contact_annotate, params: {mode: auto}, prefer_ref: "contacts/{episode}"}
  - {id: tokenize, stage: tokenize}
  - id: finetune
    stage: train
    # hand_noise and idle_m: the rollout's robustness (see stages/train.py and docs/BENCHMARKS.md, "Deploy")
    params: {stage: finetune, steps: 4000, batch_size: 32, lr: 5.0e-4, warmup_steps: 50, hand_noise: 0.05, idle_m: 0.001}
    inputs: {dataset: tokenize, init: pretrain}
    ref: demo/finetune
  # --- the robot in simulation, the paper's protocol at a small size
  - id: deploy
    stage: deploy
    # the demonstrations at half speed (policy_fps 15 for 30 fps videos: the arm tracks them better), so 30 s
    # per trial; the robot first moves to the demonstrations' mean first hand (start: demonstrations)
    # the robot's cameras at the demonstrations' resolution, so deploy perceives objects as extraction did;
    # hand_history commanded: the policy's own last plan as its hand token, human-shaped (the robot's FK is
    # not); 0.44 against fk+residual's 0.25 over three training seeds and both methods (docs/closed_loop.md)
    params: {cells: [0, 1], trials_per_cell: 2, timeout_s: 30, policy_fps: 15, resolution: [640, 360], videos: 2,
             hand_history: commanded}
    inputs: {policy: finetune}
    ref: demo/deploy

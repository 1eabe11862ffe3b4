# The paper's pick-and-place at full settings: 100 demonstrations per object (500), 640x360 stereo,
# the 24-trial protocol per object. `dppipe run manifests/pick_place.yaml` (see the README for the time).
name: pick_place
sources:
  pretrain: ../cache/pick_place/videos_pretrain   # the diverse synthetic corpus (no contacts)
  task: ../cache/pick_place/videos_task           # pick-and-place demonstrations of the five objects
synth:
  pretrain: {task: pick-place, diverse: true, episodes: 1000, seed: 100, resolution: [640, 360],
             objects: [bottle, box, ball, towel, teddy]}
  task: {task: pick-place, episodes: 500, seed: 0, resolution: [640, 360],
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
    # the demo's policy settings (manifests/smoke/demo.yaml): frame target+world, hand-token noise, pauses
    params: {stage: pretrain, steps: 20000, batch_size: 64, frame: target+world, hand_noise: 0.05, idle_m: 0.001}
    inputs: {dataset: tokenize_pre}
    ref: pick_place/pretrain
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
    params: {stage: finetune, steps: 40000, batch_size: 64, hand_noise: 0.05, idle_m: 0.001}
    inputs: {dataset: tokenize, init: pretrain}
    ref: pick_place/finetune
  # --- the robot in simulation, the paper's protocol (4 cells x 6 trials per object)
  - id: deploy
    stage: deploy
    # the demonstrations at half speed and the hand token of the demo (docs/closed_loop.md); the paper's
    # 1-minute timeout (the default)
    params: {policy_fps: 15, hand_history: commanded}
    inputs: {policy: finetune}
    ref: pick_place/deploy

spec:
  algo: ppo
  stages:
  - scene3
  timesteps: 0
  preset: fast
  network: null
  n_envs: null
  seed: 50
  out: runs/s26-soft
  mode: physics
  small: false
  promote_at: 0.9
  window: 50
  new_map_every: 10
  checkpoint_every: 20000
  checkpoint_every_s: 300.0
  snapshot_every: 0
  max_buffer_gb: 4.0
  overrides:
    depth:
      mount_height_m: 1.0
      tilt_deg: 35
  hyper:
    separate_networks: true
    normalize_reward: true
    heading_gain: 10.0
    seen_fan: 16
  init: assets/agents/ppo_scene2_fan
  bc_episodes: 24
  bc_noise: 0.2
  bc_epochs: 4
  bc_expert: local-seen-fan
  dagger_iters: 1
  bc_soft: 0.1
  command: lunar-demo train --algo ppo --stages scene3 --timesteps 0 --preset fast
    --seed 50 --out runs/s26-soft --mode physics --promote-at 0.9 --window 50 --new-map-every
    10 --checkpoint-every 20000 --set depth.mount_height_m=1.0 --set depth.tilt_deg=35
    --hp separate_networks=true --hp normalize_reward=true --hp heading_gain=10 --hp
    seen_fan=16 --init assets/agents/ppo_scene2_fan --bc-episodes 24 --bc-noise 0.2
    --bc-epochs 4 --bc-expert local-seen-fan --dagger-iters 1 --bc-soft 0.1
  device: auto
  torch_threads: 1
preset:
  network: paper
  n_envs: 2
  n_steps: 256
  batch_size: 128
  n_epochs: 4
  gamma: 0.99
  gae_lambda: 0.95
  clip_range: 0.2
  actor_lr: 0.0003
  critic_lr: 0.0003
  ent_coef: 0.01
  vf_coef: 0.5
  max_grad_norm: 0.5
  separate_networks: true
  heading_gain: 10.0
  normalize_reward: true
  ent_anneal: false
  aux_hazard: 0.0
  hazard_shaping: 0.0
  guide_turn: 0.0
  guide_straight: 0.0
  guide_goal: 0.0
  mirror_symmetry: 0.0
  seen_fan: 16
stages:
  scene3:
    name: scene3
    description: "Scene 3: 1 km real-like lunar terrain, goal 200 m away (paper \xA7\
      5.1)"
    terrain:
      source: dem
      size_m: 1000.0
      cell_m: 0.5
      fbm_amplitude_m: 0.04
      hurst: 0.8
      fbm_max_wavelength_m: 100.0
      relief_amplitude_m: 3.0
      relief_wavelength_m: 500.0
      craters:
        density_k: 0.079
        exponent: 2.0
        density_scale: 0.6
        d_min: 4.0
        d_max: 250.0
        depth_ratio: 0.11
        depth_ratio_jitter: 0.015
        rim_ratio: 0.036
        floor_ratio: 0.2
        flank_exponent: 3.0
        flank_extent: 2.0
        degradation_max: 0.7
      rocks:
        density_k: 0.0003
        exponent: 2.482
        density_scale: 1.0
        d_min: 0.5
        d_max: 2.0
        height_ratio: 0.5
      course:
        length_m: 0.0
        rotate: true
        end_clearance_m: 3.0
        on_line_fraction: 0.3
        craters: 0
        crater_d_min: 2.0
        crater_d_max: 6.0
        crater_offset_sd: 0.6
        crater_gap_m: 2.0
        rocks: 0
        rock_d_min: 0.5
        rock_d_max: 1.2
        rock_offset_sd_m: 0.6
      dem_path: Shoemaker_final_adj_5mpp_surf.tif
      dem_vertical_scale: 1.0
      dem_horizontal_scale: 1.0
      dem_fallback: true
      dem_add_detail: true
      memory_budget_mb: 512.0
    reward:
      alpha_s: 1.0
      d_goal: 1.0
      d_min: 0.5
      goal_reward: 10.0
      collision_penalty: 10.0
      attitude_penalty: 10.0
      theta_max: 20.0
      phi_max: 20.0
      slip_a: 0.07
      slip_b: 0.1
      slip_c: 1.32
      slip_d: 0.16
      slip_source: model
    rover:
      length_m: 0.51
      width_m: 0.43
      height_m: 0.25
      mass_kg: 17.0
      wheel_radius_m: 0.098
      wheel_width_m: 0.05
      wheelbase_m: 0.262
      track_m: 0.37
      friction: 0.8
      wheel_max_force_n: 2.0
      skid_track_factor: 1.65
      max_accel_mps2: 1.0
      kinematic_ramp: false
      v_max: 1.0
      omega_max: 1.0
    lidar:
      beams: 180
      fov_deg: 180.0
      range_min_m: 0.1
      range_max_m: 20.0
      stack: 3
      mount_height_m: 0.3
      mount_forward_m: 0.12
    depth:
      enabled: true
      width: 80
      height: 80
      hfov_deg: 57.0
      vfov_deg: 43.0
      range_min_m: 0.1
      range_max_m: 10.0
      stack: 4
      tilt_deg: 35.0
      mount_height_m: 1.0
      mount_forward_m: 0.25
    task: random
    goal_distance_m: 200.0
    start_radius_m: 5.0
    start_yaw_jitter_deg: 30.0
    map_margin_m: 2.0
    max_steps: 3000
    control_dt: 0.2
    physics_dt: 0.008333333333333333
    gravity: 1.62
    mode: kinematic
    max_spawn_slope_deg: 12.0
    connected_task_slope_deg: 15.0
    new_map_every: 10
    state_attitude: false
git_revision: 67b47b7
command: lunar-demo train --algo ppo --stages scene3 --timesteps 0 --preset fast --seed
  50 --out runs/s26-soft --mode physics --promote-at 0.9 --window 50 --new-map-every
  10 --checkpoint-every 20000 --set depth.mount_height_m=1.0 --set depth.tilt_deg=35
  --hp separate_networks=true --hp normalize_reward=true --hp heading_gain=10 --hp
  seen_fan=16 --init assets/agents/ppo_scene2_fan --bc-episodes 24 --bc-noise 0.2
  --bc-epochs 4 --bc-expert local-seen-fan --dagger-iters 1 --bc-soft 0.1
python: 3.11.7

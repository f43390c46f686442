hydra:
  run:
    dir: outputs/ablate/${name}/${now:%Y-%m-%d_%H-%M-%S}
  sweep:
    dir: /root/out/ablation_paper
    subdir: ${hydra.job.num}
  launcher:
    _target_: hydra._internal.core_plugins.basic_launcher.BasicLauncher
  sweeper:
    _target_: hydra._internal.core_plugins.basic_sweeper.BasicSweeper
    max_batch_size: null
    params:
      cell.profile: lk_anchored,sift,xfeat,xfeat_rotref
  help:
    app_name: ${hydra.job.name}
    header: '${hydra.help.app_name} is powered by Hydra.

      '
    footer: 'Powered by Hydra (https://hydra.cc)

      Use --hydra-help to view Hydra specific help

      '
    template: '${hydra.help.header}

      == Configuration groups ==

      Compose your configuration from those groups (group=option)


      $APP_CONFIG_GROUPS


      == Config ==

      Override anything in the config (foo.bar=value)


      $CONFIG


      ${hydra.help.footer}

      '
  hydra_help:
    template: 'Hydra (${hydra.runtime.version})

      See https://hydra.cc for more info.


      == Flags ==

      $FLAGS_HELP


      == Configuration groups ==

      Compose your configuration from those groups (For example, append hydra/job_logging=disabled
      to command line)


      $HYDRA_CONFIG_GROUPS


      Use ''--cfg hydra'' to Show the Hydra config.

      '
    hydra_help: ???
  hydra_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][HYDRA] %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
    root:
      level: INFO
      handlers:
      - console
    loggers:
      logging_example:
        level: DEBUG
    disable_existing_loggers: false
  job_logging:
    version: 1
    formatters:
      simple:
        format: '[%(asctime)s][%(name)s][%(levelname)s] - %(message)s'
    handlers:
      console:
        class: logging.StreamHandler
        formatter: simple
        stream: ext://sys.stdout
      file:
        class: logging.FileHandler
        formatter: simple
        filename: ${hydra.runtime.output_dir}/${hydra.job.name}.log
    root:
      level: INFO
      handlers:
      - console
      - file
    disable_existing_loggers: false
  env: {}
  mode: MULTIRUN
  searchpath: []
  callbacks:
    aggregate:
      _target_: kpservo.batch.ablation.AggregateCallback
  output_subdir: .hydra
  overrides:
    hydra:
    - hydra/launcher=basic
    - hydra.sweep.dir=/root/out/ablation_paper
    task:
    - ablation=paper
  job:
    name: ablate
    chdir: false
    override_dirname: ablation=paper
    id: ???
    num: ???
    config_name: ablate
    env_set: {}
    env_copy: []
    config:
      override_dirname:
        kv_sep: '='
        item_sep: ','
        exclude_keys: []
  runtime:
    version: 1.3.8
    version_base: '1.3'
    cwd: /work/main
    config_sources:
    - path: hydra.conf
      schema: pkg
      provider: hydra
    - path: /work/main/conf
      schema: file
      provider: main
    - path: ''
      schema: structured
      provider: schema
    output_dir: ???
    choices:
      ablation: paper
      hydra/env: default
      hydra/callbacks: null
      hydra/job_logging: default
      hydra/hydra_logging: default
      hydra/hydra_help: default
      hydra/help: default
      hydra/sweeper: basic
      hydra/launcher: basic
      hydra/output: default
  verbose: false
name: paper
worlds: 256
seed: 0
max_batch: 1024
world:
  fovy_deg: 35.0
  slide_range_m: 0.08
  hinge_range_deg: 120.0
  max_tilt_deg: 30.0
  dt_s: 0.1
  substeps: 10
engine:
  num_keypoints: 128
  num_hypotheses: 128
  ident_steps: 120
  servo_steps: 300
  ransac_min_inliers: 6
  ident_init_fraction: 0.25
  servo_range_fraction: 0.5
  tol_t_m: 0.005
  tol_r_deg: 1.0
  hold_steps: 5
  derivative_alpha: 0.3
cell:
  profile: lk_anchored
  pixel_noise_scale: 1.0
  pixel_sigma_px: null
  depth_sigma_rel: null
  outlier_rate: null
  dropout_rate: null
  gains: paper
  ransac_threshold_m: 0.02
  tilt_deg: null
  num_keypoints: null
  num_hypotheses: null
vmap:
  profile: null
  pixel_noise_scale: null
  pixel_sigma_px:
  - 0.25
  - 0.5
  - 1.0
  - 2.0
  - 4.0
  depth_sigma_rel: null
  outlier_rate: null
  dropout_rate: null
  gains:
  - paper
  - soft
  - stiff
  ransac_threshold_m: null
gain_sets:
  paper:
  - 0.2
  - 0.3
  soft:
  - 0.1
  - 0.2
  stiff:
  - 0.4
  - 0.3
jax_cache_dir: ~/.cache/kpservo/jax
aggregate: true
write_worlds: true

site_name: flexflip
site_description: Robot experiments for flex-and-flip grasping of thin flexible strips
docs_dir: docs
strict: true
validation:
  links:
    not_found: warn
    anchors: warn
nav:
  - Home: index.md
  - User guide:
      - A first sweep: guide/first-sweep.md
      - A real rig: guide/real-rig.md
      - Unattended runs: guide/unattended.md
      - Several rigs, one sweep: guide/several-rigs.md
  - Methods:
      - The fit: methods/fit.md
      - Adaptive sweeps: methods/adaptive.md
      - The sentinel: methods/sentinel.md
      - Mechanics: methods/mechanics.md
  - Reference:
      - Every command: reference/commands.md
      - Exit codes: reference/exit-codes.md
      - The run directory: reference/files.md
      - The mock rig: reference/mock-rig.md
      - Tests and benchmarks: reference/tests.md

site_name: gdsmc
site_description: Differentiable sliding-mode control of continuum robots, in JAX.
repo_name: gdsmc
docs_dir: docs
strict: true
validation:
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn

theme:
  name: material
  features:
    - navigation.sections
    - navigation.top
    - content.code.copy
  palette:
    - scheme: default
      toggle:
        icon: material/brightness-7
        name: Dark mode
    - scheme: slate
      toggle:
        icon: material/brightness-4
        name: Light mode

markdown_extensions:
  - admonition
  - attr_list
  - tables
  - toc:
      permalink: true
  - pymdownx.highlight
  - pymdownx.superfences
  - pymdownx.arithmatex:
      generic: true

plugins:
  - search
  - mkdocstrings:
      handlers:
        python:
          paths: [.]
          options:
            docstring_style: google
            show_root_heading: true
            show_root_full_path: false
            show_source: false
            heading_level: 3
            members_order: source
            show_signature_annotations: true
            separate_signature: true
            merge_init_into_class: true
            filters: ["!^_"]

nav:
  - Home: index.md
  - Getting started: getting-started.md
  - Tutorials:
      - Your own plant: tutorials/own-plant.md
      - The SMC family and your own law: tutorials/smc-family.md
      - Your own tuning loop: tutorials/tuning-loop.md
  - Guides:
      - Sweeps and robust tuning: sweeps.md
      - The digital loop: digital.md
      - Soft robots from SoRoMoX: soft-robots.md
      - More modules: n-modules.md
  - The paper: paper.md
  - Results:
      - Results: results.md
      - Tuners compared: tuners.md
      - "Run records":
          - Robustness sweep: robust_results.md
          - SMC family comparison: compare_results.md
          - Digital loop: digital_results.md
          - Soft robot: soft_robot_results.md
          - Soft robot (--quick): soft_robot_quick_results.md
          - More modules: more_modules_results.md
          - Tuner showdown: tuners_results.md
  - Performance: performance.md
  - API reference: api.md

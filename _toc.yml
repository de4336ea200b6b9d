format: jb-book
root: book/index
chapters:
  - file: book/intro
  - file: book/method
  - file: book/data
  - file: book/results
    sections:
      - file: notebooks/table1
      - file: notebooks/figure2
  - file: book/ablations
    sections:
      - file: notebooks/ablation
      - file: notebooks/rho_sweep
      - file: notebooks/gradient_sign
  - file: book/findings
  - file: book/reproducing
  - file: book/api

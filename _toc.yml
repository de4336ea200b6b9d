format: jb-book
root: book/index
chapters:
  - file: book/intro
  - file: book/method
  - file: book/api

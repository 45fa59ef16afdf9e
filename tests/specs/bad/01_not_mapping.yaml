# expect: 2 (top level)
- just
- a list

# expect: 2 malformed YAML
plant: {builtin: point_mass
task: [

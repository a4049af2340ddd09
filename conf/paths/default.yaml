# Output root of a run. A rerun of the same config lands in the same folder and
# resumes; nothing is timestamped.
root: data/runs
out: ${paths.root}/${name}

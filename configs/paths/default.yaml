# Everything a run writes goes under output_dir; generated datasets are cached in data_dir.
root_dir: ${oc.env:LFO_ROOT,.}
data_dir: ${oc.env:LFO_DATA_DIR,${paths.root_dir}/data}
log_dir: ${paths.root_dir}/logs
output_dir: ${hydra:runtime.output_dir}

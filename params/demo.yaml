# make demo: the node's settings for this device (node.profile: auto; `mapper --help`), and where
# the files go. Any setting given here overrides the profile's.
/**:
  ros__parameters:
    node:
      output_dir: out/demo
      status_period: 2.0

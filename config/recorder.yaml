# The run recorder: every tick of an active loop goes to <state_dir>/<UTC time>_<controller>/.
# One folder per `record on`, or per stretch of activity (moves and stops less than idle_stop_s
# apart share it); the oldest complete runs are pruned to stay under max_total_mb.
recorder:
  enabled: true                 # false: the daemon records nothing (rigd record is refused)
  state_dir: null               # null: $STATE_DIRECTORY/runs (systemd), else daemon.state_dir/runs
  capacity_rows: 32768          # rows, ring buffer between the loop and the writer (32 s at 1 kHz)
  flush_interval_s: 1.0         # s, rows reach the file at least this often (most a crash loses)
  poll_interval_s: 0.02         # s, how often the writer thread looks for new rows
  batch_rows: 16                # rows formatted (~12 us each) before the writer yields the GIL
  writer_realtime: true         # with realtime enabled: the writer thread at the loop's policy,
                                # one priority below (a writer preempted holding the GIL stalls the loop)
  fsync: true                   # fsync each flush: a power cut then also loses at most one interval
  max_total_mb: null            # MB on disk for all run folders; null: 20% of the filesystem
  idle_stop_s: 30.0             # s, a run not started by `record on` ends after this long not active
                                # (0: at the stop, a run per activation; null: never)

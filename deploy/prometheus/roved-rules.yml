# Recording rules and alerts for a roved deployment.
groups:
  - name: roved
    rules:
      - record: roved:oracle_budget_left
        expr: roved_oracle_budget - roved_oracle_budget_used
      - record: roved:oracle_queries:rate1m
        expr: sum by (backend, outcome) (rate(roved_oracle_queries_total[1m]))
      - record: roved:labeller_frames:rate1m
        expr: sum by (instance) (rate(roved_labeller_frames_total[1m]))
      # Per replica by its name (the router's count of the frames each
      # replica embedded); instance above is the replica's address.
      - record: roved:replica_frames:rate1m
        expr: sum by (replica) (rate(roved_router_frames_embedded_total[1m]))
      - record: roved:env_steps:rate1m
        expr: sum(rate(roved_actor_env_steps_total[1m]))
      - alert: OracleBudgetNearlySpent
        expr: roved_oracle_budget_used >= 0.9 * roved_oracle_budget
        labels: {severity: warning}
        annotations:
          summary: "{{ $value }} oracle queries spent: 90 % of the budget or more"
      - alert: LabellerReplicaDown
        expr: up{compose_service="labeller"} == 0
        for: 30s
        labels: {severity: warning}
        annotations:
          summary: "labeller replica {{ $labels.instance }} does not answer /metrics"
      - alert: FrameJobsBackingUp
        expr: roved_router_frame_jobs_queued > 100
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "{{ $value }} frame jobs queued at the router for a minute: add labeller replicas"
      - alert: LearnerHeartbeatStale
        expr: time() - roved_heartbeat_timestamp_seconds{service="learner"} > 30 and roved_finished{service="learner"} == 0
        labels: {severity: critical}
        annotations:
          summary: "the learner's latest heartbeat is {{ $value | humanizeDuration }} old"
      - alert: LearnerStalled
        expr: changes(roved_learner_env_steps_total[3m]) == 0 and roved_learner_labels_pending == 0 and roved_finished{service="learner"} == 0
        labels: {severity: warning}
        annotations:
          summary: "the learner has taken no env step for 3 minutes and waits for no labels"
      - alert: LearnerDown
        expr: up{compose_service="learner"} == 0
        for: 30s
        labels: {severity: critical}
        annotations:
          summary: "the learner does not answer /metrics"

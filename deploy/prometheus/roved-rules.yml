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
      - alert: LearnerDown
        expr: up{compose_service="learner"} == 0
        for: 30s
        labels: {severity: critical}
        annotations:
          summary: "the learner does not answer /metrics"

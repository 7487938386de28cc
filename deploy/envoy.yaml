# Envoy in front of the gmflow refiner replicas: an L7, gRPC-aware balancer that picks a replica
# per request (an L4 balancer would pin each client's HTTP/2 connection to one replica).
#
# This file is a TEMPLATE: deploy/render_envoy.py fills its placeholders (string.Template syntax):
#   docker compose: STRICT_DNS on the `refiner` service name (compose's DNS answers with one
#                   address per replica, re-resolved every few seconds as replicas come and go);
#   tests/test_envoy.py: STATIC loopback endpoints, one per server process.
# Check a rendering with `envoy --mode validate -c rendered.yaml`.
#
# Every RPC of gmflow.v1.PoseRefiner except TrackPose is a pure function of its request, hence
# safe to retry on another replica; TrackPose keeps per-stream state in one replica and is not
# retried (the client restarts the stream).

admin:
  address:
    socket_address: { address: ${ADMIN_ADDRESS}, port_value: ${ADMIN_PORT} }

# A bound on client connections (each robot cell holds one or a few long-lived HTTP/2 ones).
overload_manager:
  resource_monitors:
  - name: envoy.resource_monitors.global_downstream_max_connections
    typed_config:
      "@type": type.googleapis.com/envoy.extensions.resource_monitors.downstream_connections.v3.DownstreamConnectionsConfig
      max_active_downstream_connections: 10000

static_resources:
  listeners:
  - name: grpc_ingress
    address:
      socket_address: { address: ${LISTEN_ADDRESS}, port_value: ${LISTEN_PORT} }
    # Above the server's 16 MiB message limit, so a whole request stays buffered and can be
    # replayed on a retry (Envoy gives up retrying a request larger than its buffer).
    per_connection_buffer_limit_bytes: 17825792
    filter_chains:
    - filters:
      - name: envoy.filters.network.http_connection_manager
        typed_config:
          "@type": type.googleapis.com/envoy.extensions.filters.network.http_connection_manager.v3.HttpConnectionManager
          stat_prefix: grpc_ingress
          codec_type: AUTO  # gRPC clients speak HTTP/2 with prior knowledge (h2c)
          generate_request_id: true  # x-request-id reaches the server, which logs it per request
          stream_idle_timeout: 300s  # an idle TrackPose stream is closed after this
          http2_protocol_options:
            max_concurrent_streams: 1024
          route_config:
            name: refiner
            virtual_hosts:
            - name: refiner
              domains: ["*"]
              routes:
              - match: { prefix: "/gmflow.v1.PoseRefiner/TrackPose" }
                route:
                  cluster: refiner
                  timeout: 0s  # a video stream lasts as long as the video
              - match: { prefix: "/" }
                route:
                  cluster: refiner
                  timeout: ${ROUTE_TIMEOUT}  # all tries together
                  max_stream_duration:
                    grpc_timeout_header_max: ${ROUTE_TIMEOUT}  # the client's deadline applies, capped
                  retry_policy:
                    # unavailable: a replica draining or not ready; resource-exhausted: its queue
                    # is full; reset / connect-failure / refused-stream: it died or is gone.
                    retry_on: unavailable,resource-exhausted,reset,connect-failure,refused-stream
                    num_retries: ${NUM_RETRIES}
                    per_try_timeout: ${PER_TRY_TIMEOUT}
                    retry_back_off: { base_interval: 0.02s, max_interval: 0.5s }
                    retry_host_predicate:  # retry on a replica that has not failed this request
                    - name: envoy.retry_host_predicates.previous_hosts
                      typed_config:
                        "@type": type.googleapis.com/envoy.extensions.retry.host.previous_hosts.v3.PreviousHostsPredicate
                    host_selection_retry_max_attempts: 5
          http_filters:
          - name: envoy.filters.http.grpc_stats  # per-method request/success counters
            typed_config:
              "@type": type.googleapis.com/envoy.extensions.filters.http.grpc_stats.v3.FilterConfig
              stats_for_all_methods: true
              enable_upstream_stats: true
          - name: envoy.filters.http.router
            typed_config:
              "@type": type.googleapis.com/envoy.extensions.filters.http.router.v3.Router

  clusters:
  - name: refiner
    type: ${UPSTREAM_DISCOVERY}  # STRICT_DNS (compose, Kubernetes headless Service) or STATIC
    dns_lookup_family: V4_ONLY  # DNS is re-resolved every 5 s (Envoy's default refresh rate)
    connect_timeout: 1s
    # Least-request (power of two choices) beats round-robin when calls differ in cost
    # (RefinePoses with many objects, high iteration counts).
    lb_policy: LEAST_REQUEST
    per_connection_buffer_limit_bytes: 17825792
    typed_extension_protocol_options:
      envoy.extensions.upstreams.http.v3.HttpProtocolOptions:
        "@type": type.googleapis.com/envoy.extensions.upstreams.http.v3.HttpProtocolOptions
        explicit_http_config:
          http2_protocol_options:  # gRPC upstream: HTTP/2
            connection_keepalive: { interval: 30s, timeout: 5s }
    health_checks:
    - timeout: 1s
      interval: ${HEALTH_CHECK_INTERVAL}
      # Envoy's default is 60 s until a cluster has seen traffic; replicas that come up after
      # Envoy must join quickly.
      no_traffic_interval: ${HEALTH_CHECK_INTERVAL}
      unhealthy_threshold: 2
      healthy_threshold: 1
      grpc_health_check:
        service_name: gmflow.v1.PoseRefiner  # NOT_SERVING while loading and while draining
    common_lb_config:
      # No panic routing: with most replicas down, sending to the unhealthy ones only adds
      # failed tries; clients get UNAVAILABLE and back off instead.
      healthy_panic_threshold: { value: 0.0 }
    outlier_detection:
      # gRPC statuses count as their HTTP equivalents (UNAVAILABLE = 503); resets and refused
      # connections are local-origin failures.
      consecutive_5xx: 5
      split_external_local_origin_errors: true
      consecutive_local_origin_failure: 2
      interval: 2s
      base_ejection_time: 10s
      max_ejection_percent: 50
    circuit_breakers:
      thresholds:
      - priority: DEFAULT
        max_connections: 1024
        max_pending_requests: 1024
        max_requests: 1024
        # Retries in flight may be at most 25 % of the requests in flight, so an overloaded
        # fleet is not buried under its own retries -- but never fewer than one replica's
        # capacity (GMFLOW_WORKERS 2 + GMFLOW_QUEUE_SIZE 8), so that every call a dying replica
        # held can be retried at once (tests/test_envoy.py kills one mid-run).
        retry_budget:
          budget_percent: { value: 25.0 }
          min_retry_concurrency: 10
    load_assignment:
      cluster_name: refiner
      endpoints:
      - lb_endpoints: ${UPSTREAM_LB_ENDPOINTS}

"""The one place where domain errors become gRPC status codes, plus RPC metrics and the
per-request id.  Every mapping is tested in tests/test_server_errors.py."""

from __future__ import annotations

import logging
import time
import uuid
from contextlib import contextmanager
from typing import Iterator

import grpc

from service import errors
from service.logs import request_id
from service.telemetry import Telemetry

log = logging.getLogger(__name__)

STATUS_OF: dict[type[errors.RefinerError], grpc.StatusCode] = {
    errors.InvalidArgument: grpc.StatusCode.INVALID_ARGUMENT,
    errors.NotFound: grpc.StatusCode.NOT_FOUND,
    errors.Overloaded: grpc.StatusCode.RESOURCE_EXHAUSTED,
    errors.ShuttingDown: grpc.StatusCode.UNAVAILABLE,
    errors.DeadlineExceeded: grpc.StatusCode.DEADLINE_EXCEEDED,
    errors.Cancelled: grpc.StatusCode.CANCELLED,
    errors.ModelError: grpc.StatusCode.FAILED_PRECONDITION,
}


def status_for(exc: BaseException) -> tuple[grpc.StatusCode, str]:
    for cls in type(exc).__mro__:
        if cls in STATUS_OF:
            return STATUS_OF[cls], str(exc)
    return grpc.StatusCode.INTERNAL, f"internal error (request id {request_id.get()}); see the server log"


def _split(method: str) -> tuple[str, str]:
    parts = method.rsplit("/", 2)
    return (parts[-2], parts[-1]) if len(parts) >= 2 else ("", method)


class ErrorMappingInterceptor(grpc.ServerInterceptor):
    def __init__(self, telemetry: Telemetry) -> None:
        self.telemetry = telemetry

    def intercept_service(self, continuation, handler_call_details):
        handler = continuation(handler_call_details)
        if handler is None:
            return None
        service, method = _split(handler_call_details.method)
        metadata = dict(handler_call_details.invocation_metadata or ())
        rid_header = metadata.get("x-request-id", "")
        tel = self.telemetry

        def begin(request=None) -> float:
            rid = rid_header or getattr(request, "request_id", "") or uuid.uuid4().hex[:16]
            request_id.set(rid)
            tel.started.labels(service, method).inc()
            return time.perf_counter()

        def finish(t0: float, code: grpc.StatusCode) -> None:
            tel.handled.labels(service, method, code.name).inc()
            tel.handling.labels(service, method).observe(time.perf_counter() - t0)

        def fail(exc: BaseException, context, t0: float):
            code, message = status_for(exc)
            if code == grpc.StatusCode.INTERNAL:
                log.exception("unexpected error in %s", method)
            elif code not in (grpc.StatusCode.RESOURCE_EXHAUSTED,):
                log.info("%s -> %s: %s", method, code.name, message)
            finish(t0, code)
            context.abort(code, message)

        # Requests are deserialised here rather than by gRPC: gRPC answers bytes that do not
        # parse with INTERNAL ("Exception deserializing request!"), which is the client's
        # fault, so it becomes INVALID_ARGUMENT (and is counted in the metrics).
        deserialize = handler.request_deserializer or (lambda data: data)

        def parse_single(data, context):
            """(request, t0) of a unary-request call; an unparsable request is answered here."""
            try:
                request = _parse(deserialize, data, "request")
            except errors.InvalidArgument as exc:
                fail(exc, context, begin(None))
            return request, begin(request)

        @contextmanager
        def mapped(context, t0: float) -> Iterator[None]:
            """Runs the handler body: domain errors and crashes become statuses, success is counted."""
            try:
                yield
            except errors.RefinerError as exc:
                fail(exc, context, t0)
            except Exception as exc:  # noqa: BLE001 - mapped to INTERNAL, logged with traceback
                if _is_abort(exc):
                    raise
                fail(exc, context, t0)
            finish(t0, grpc.StatusCode.OK)

        if handler.unary_unary:
            def unary_unary(data, context):
                request, t0 = parse_single(data, context)
                with mapped(context, t0):
                    return handler.unary_unary(request, context)

            return grpc.unary_unary_rpc_method_handler(unary_unary, None, handler.response_serializer)

        if handler.stream_stream:
            def stream_stream(data, context):
                t0 = begin(None)
                requests = (_parse(deserialize, item, f"message[{i}]") for i, item in enumerate(data))
                with mapped(context, t0):
                    yield from handler.stream_stream(requests, context)

            return grpc.stream_stream_rpc_method_handler(stream_stream, None, handler.response_serializer)

        if handler.unary_stream:
            def unary_stream(data, context):
                request, t0 = parse_single(data, context)
                with mapped(context, t0):
                    yield from handler.unary_stream(request, context)

            return grpc.unary_stream_rpc_method_handler(unary_stream, None, handler.response_serializer)
        return handler  # stream-unary: none in this API


def _parse(deserialize, data, field: str):
    """One request message from its wire bytes; bytes that do not parse are the client's error."""
    try:
        return deserialize(data)
    except Exception:  # noqa: BLE001 - protobuf raises DecodeError (and others on odd input)
        raise errors.InvalidArgument(field, "is not a valid serialized protobuf message of this method") from None


def _is_abort(exc: BaseException) -> bool:
    """``context.abort`` raises a bare, argument-less ``Exception`` that must propagate."""
    return type(exc) is Exception and not exc.args

"""An OpenAPI 3.1 document generated from the loaded services' specs."""

from __future__ import annotations

from typing import Any

from brass import __version__, codecs
from brass_server.registry import ServiceVersion

__all__ = ["openapi_document"]

_ERROR = {
    "type": "object",
    "required": ["error"],
    "properties": {
        "error": {
            "type": "object",
            "required": ["type", "message"],
            "properties": {"type": {"type": "string"}, "message": {"type": "string"}},
        }
    },
}
_ERROR_RESPONSES = {
    str(status): {
        "description": text,
        "content": {"application/json": {"schema": {"$ref": "#/components/schemas/Error"}}},
    }
    for status, text in [
        (400, "bad input (the body names the field)"),
        (404, "unknown service, version, method or dataset"),
        (413, "body too large"),
        (500, "the service raised"),
        (503, "no worker took the call in time"),
        (504, "deadline passed"),
    ]
}


def _json(description: str, schema: dict[str, Any] | None = None) -> dict[str, Any]:
    return {
        "description": description,
        "content": {"application/json": {"schema": schema or {"type": "object"}}},
    }


def _method_operation(service: ServiceVersion, name: str) -> dict[str, Any]:
    method = service.spec.raw["methods"][name]
    inputs = {i["name"]: {**i["schema"], "description": i.get("doc", "")} for i in method["inputs"]}
    for item in method["inputs"]:
        if "default" in item:
            inputs[item["name"]]["default"] = item["default"]
    body = {
        "type": "object",
        "properties": inputs,
        "required": [i["name"] for i in method["inputs"] if i.get("required", True)],
        "additionalProperties": False,
    }
    outputs = {
        "type": "object",
        "properties": {o["name"]: o["schema"] for o in method["outputs"]},
    }
    parameters: list[dict[str, Any]] = [
        {
            "name": r["name"],
            "in": "query",
            "required": True,
            "description": f"dataset bound to data resource {r['name']!r} (name or name@version)",
            "schema": {"type": "string"},
        }
        for r in service.spec.data_resources
    ]
    parameters += [
        {
            "name": "async",
            "in": "query",
            "required": False,
            "schema": {"type": "string"},
            "description": "1: answer 202 with a call id at once",
        },
        {
            "name": "timeout_s",
            "in": "query",
            "required": False,
            "schema": {"type": "number"},
            "description": "deadline of the call in seconds",
        },
    ]
    content = {fmt: {"schema": body} for fmt in codecs.FORMATS}
    return {
        "operationId": f"{service.name.replace('/', '_')}_{name}",
        "summary": (method.get("doc") or name).splitlines()[0],
        "description": method.get("doc", ""),
        "tags": [service.name],
        "parameters": parameters,
        "requestBody": {"required": True, "content": content},
        "responses": {
            "200": {
                "description": "the outputs",
                "content": {fmt: {"schema": outputs} for fmt in codecs.FORMATS},
            },
            "202": _json(
                "accepted (async=1)",
                {"type": "object", "properties": {"call_id": {"type": "string"}}},
            ),
            **_ERROR_RESPONSES,
        },
    }


def openapi_document(services: list[ServiceVersion]) -> dict[str, Any]:
    paths: dict[str, Any] = {
        "/services": {
            "get": {
                "operationId": "list_services",
                "summary": "Loaded services",
                "responses": {"200": _json("the services")},
            }
        },
        "/healthz": {
            "get": {
                "operationId": "health",
                "summary": "Health",
                "responses": {"200": _json("healthy")},
            }
        },
        "/calls/{call_id}": {
            "parameters": [
                {"name": "call_id", "in": "path", "required": True, "schema": {"type": "string"}}
            ],
            "get": {
                "operationId": "call_status",
                "summary": "Status and result of a call",
                "parameters": [
                    {
                        "name": "wait_s",
                        "in": "query",
                        "required": False,
                        "description": "answer once the call is over, or after this long",
                        "schema": {"type": "number", "minimum": 0, "maximum": 60},
                    }
                ],
                "responses": {"200": _json("status"), "404": _ERROR_RESPONSES["404"]},
            },
            "delete": {
                "operationId": "cancel_call",
                "summary": "Cancel a call",
                "responses": {
                    "200": _json("cancelled"),
                    "202": _json("cancelling"),
                    "404": _ERROR_RESPONSES["404"],
                },
            },
        },
        "/datasets": {
            "get": {
                "operationId": "list_datasets",
                "summary": "Datasets",
                "responses": {"200": _json("the datasets")},
            }
        },
    }
    for service in services:
        paths[f"/services/{service.name}"] = {
            "get": {
                "operationId": f"{service.name.replace('/', '_')}_describe",
                "summary": f"Description of {service.name}",
                "tags": [service.name],
                "responses": {"200": _json("the service's spec")},
            }
        }
        for method in service.spec.methods:
            paths[f"/services/{service.name}/{method}"] = {
                "post": _method_operation(service, method)
            }
    return {
        "openapi": "3.1.0",
        "info": {
            "title": "Brass",
            "version": __version__,
            "description": "Robotics and automation algorithms as web services.",
        },
        "paths": paths,
        "components": {"schemas": {"Error": _ERROR}},
    }

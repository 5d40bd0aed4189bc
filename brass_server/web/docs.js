// Swagger UI (vendored by the swagger-ui-py package) over this gateway's /openapi.json.
window.ui = SwaggerUIBundle({
  url: "/openapi.json",
  dom_id: "#swagger-ui",
  deepLinking: true,
  displayRequestDuration: true,
  tryItOutEnabled: true,
  requestInterceptor: (request) => {
    const key = sessionStorage.getItem("brass-api-key");
    if (key && request.url.startsWith(window.location.origin)) request.headers.Authorization = `Bearer ${key}`;
    return request;
  },
});

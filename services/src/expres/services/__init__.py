"""Server-side packages: memory service, policy, inference service and trainer worker."""

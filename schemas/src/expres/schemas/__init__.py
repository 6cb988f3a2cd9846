"""Request and response contracts shared by the services and the clients (pydantic only)."""

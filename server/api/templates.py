"""The admin pages' Jinja2 templates (web/admin), shared by the login pages (auth.py) and the
dashboard pages (admin_pages.py)."""

from __future__ import annotations

from fastapi.templating import Jinja2Templates

from server.config import ROOT

templates = Jinja2Templates(directory=ROOT / "web" / "admin")

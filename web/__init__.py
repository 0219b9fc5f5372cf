"""Static assets of the UI (theme, help text, replay banner), shipped as package data so a wheel
install finds them too. Read them through `app.ui.web_assets`."""

"""The annotation web app: workers draw dimension lines, requesters export popup.annotations/1."""

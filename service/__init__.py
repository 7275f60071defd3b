"""ogm-serve: the HTTP service over the streaming runtime (FastAPI + uvicorn).

Never imports torch; the runtime image has none. Entry point :func:`ogm_service.cli.main`,
application factory :func:`ogm_service.app.create_app`, wire formats :mod:`ogm_service.codec`.
"""

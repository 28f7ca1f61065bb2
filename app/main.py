"""The web app: ``create_app(settings)`` builds the FastAPI application.

At start-up the database is migrated to the newest revision, the keys of the replays' signed
links are read (the first one made if there is none; :mod:`app.replay.signing`) and the learning
worker resumes every unfinished session; at shutdown the learner thread finishes its current
task and the computations still queued or running are dropped (the next start computes them
again).

Around every request: every response gets the security headers and its Content-Security-Policy
(:class:`app.api.headers.SecurityHeaders`; the API docs at ``/docs`` load nothing from outside,
:mod:`app.api.docs`); bodies above ``settings.max_body_bytes`` get 413
(:class:`app.api.limits.BodySizeLimit`); creating sessions is limited per client address and in
total (429, :mod:`app.api.ratelimit`); a path, query string or header that holds a NUL, or that is
not UTF-8 once percent-decoded, gets 422 before any route runs (:mod:`app.api.edge`; request
bodies: :class:`app.sessions.schemas.RequestBody`); CORS is closed (no CORS headers at all) unless
``settings.cors_origins`` names origins. Every error is a JSON ``{"detail": ...}`` that encodes
whatever the request held, with long echoed values cut (:mod:`app.api.errors`).
"""

from __future__ import annotations

from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.cors import CORSMiddleware
from fastapi.routing import APIRoute
from fastapi.staticfiles import StaticFiles

from app.api.deps import STATIC_DIR
from app.api.docs import DOCS_URL, docs_router
from app.api.edge import StorableRequests
from app.api.errors import install_error_handlers
from app.api.headers import SecurityHeaders
from app.api.inline import viser_client_sources
from app.api.limits import BodySizeLimit
from app.api.ratelimit import CreationLimits, JoinLimits
from app.api.routes import domains, health, pages, replays, selectors, sessions, studies
from app.api.routes.replays import VISER_CLIENT_DIR
from app.replay.record import Replays
from app.replay.service import ReplayService
from app.replay.signing import LinkKeys
from app.sessions.service import Service
from app.settings import Settings
from app.studies.framing import FrameOrigins, may_be_framed
from app.studies.participants import Participants
from app.studies.service import Studies
from db.engine import make_engine
from db.migrate import upgrade

__all__ = ["create_app", "STATIC_DIR"]

API_PREFIX = "/api/v1"


def create_app(settings: Settings | None = None) -> FastAPI:
    """The application over ``settings.database_url`` (default: from the environment)."""
    settings = settings if settings is not None else Settings.from_env()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        engine = make_engine(settings.database_url)
        upgrade(engine)
        learner = None
        if settings.learner_jobs:
            # imported here: the job engine is the [postgres] extra, absent from a base install
            from app.jobs import conninfo, job_app, prepare_database
            from app.learner.jobs import JobLearner

            prepare_database(settings.database_url)
            queue, listen = job_app(settings.database_url), conninfo(settings.database_url)

            def learner(service: Service) -> JobLearner:
                return JobLearner(queue, service.reader, service.sessionmaker, service.changes,
                                  listen)
        links = (LinkKeys.fixed(settings.link_secrets) if settings.link_secrets
                 else LinkKeys.from_database(engine))
        links.start()  # re-read now and then: another process may rotate them
        service = Service(
            engine, compute_workers=settings.compute_workers, admin_token=settings.admin_token,
            learner=learner, links=links,
        )
        app.state.settings, app.state.service = settings, service
        app.state.studies = Studies(service, join_expire_s=settings.join_expire_s)
        app.state.participants = Participants(app.state.studies)
        app.state.frame_origins = FrameOrigins(service)
        app.state.replays = ReplayService(service, Replays(settings.data_dir))
        if settings.run_worker:
            service.start(resume=settings.resume)
        try:
            yield
        finally:
            service.stop()
            links.stop()
            app.state.replays.close()
            engine.dispose()

    app = FastAPI(
        title="tpq",
        summary="Learn a policy from trajectory preference queries",
        version="0.1.0",
        lifespan=lifespan,
        docs_url=None,  # served from installed files below, not from a CDN
        redoc_url=None,
    )

    install_error_handlers(app)  # every error body JSON that encodes (app.api.errors)
    app.state.creation_limits = CreationLimits(  # POST /api/v1/sessions: 429 beyond these
        session_rate=settings.session_rate,
        session_burst=settings.session_burst,
        max_active_sessions=settings.max_active_sessions,
    )
    app.state.join_limits = JoinLimits(  # GET /studies/{id}/join: a 429 page beyond these
        address_rate=settings.join_rate, address_burst=settings.join_burst,
        study_rate=settings.study_join_rate, study_burst=settings.study_join_burst,
    )

    docs, docs_sources = docs_router(app.title, app.openapi_url or "/openapi.json")
    app.include_router(docs)
    app.include_router(health.router, prefix=API_PREFIX)
    app.include_router(domains.router, prefix=API_PREFIX)
    app.include_router(selectors.router, prefix=API_PREFIX)
    app.include_router(sessions.router, prefix=API_PREFIX)
    app.include_router(studies.api_router, prefix=API_PREFIX)
    app.include_router(studies.participant_router, prefix=API_PREFIX)
    app.include_router(studies.pages_router)
    app.include_router(replays.router)  # replays and the viser client
    app.include_router(pages.router)
    # a catch-all mount goes last, after every route
    if STATIC_DIR.is_dir():
        app.mount("/", StaticFiles(directory=STATIC_DIR, html=True), name="static")
    # innermost of the middlewares: its 422 gets the CORS and security headers, and the body
    # (bounded by BodySizeLimit) is read before it answers; it names a path's parameters by
    # the API's paths and the pages' (included without a prefix, outside the schema)
    pages_paths = [r.path for r in (*studies.pages_router.routes, *pages.router.routes)
                   if isinstance(r, APIRoute)]  # all of them: no mount, no websocket
    app.add_middleware(StorableRequests,
                       paths=lambda: [*app.openapi()["paths"], *pages_paths])
    if settings.cors_origins:
        app.add_middleware(
            CORSMiddleware,
            allow_origins=list(settings.cors_origins),
            allow_methods=["GET", "POST", "PATCH", "DELETE"],
            allow_headers=["Authorization", "Content-Type"],
        )
    app.add_middleware(BodySizeLimit, max_bytes=settings.max_body_bytes)
    app.add_middleware(  # outermost: every response gets the headers, a 413 too
        SecurityHeaders,
        by_prefix={
            "/viser-client": viser_client_sources(VISER_CLIENT_DIR / "index.html"),
            DOCS_URL: docs_sources,
        },
        # a study's participant pages may be framed by its frame_origins (app.studies.framing)
        framing=lambda path, query: app.state.frame_origins.origins(path, query),
        may_frame=may_be_framed,
    )
    return app

"""The deployment checks (`make deploy-check`): they start real clusters, so `make test` leaves them out."""
